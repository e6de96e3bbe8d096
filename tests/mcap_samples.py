"""Small stereo sequences and hand-made MCAP logs for the MCAP tests (test helper, not library code).

Logs are written with the official writers (``mcap_ros2.writer``, ``mcap.writer``); the hand-made ones let
a test build exactly the defect it checks (swapped cameras, odd encodings, stamps going backwards...).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from model.camera import StereoCalibration
from model.data.ros2_msgdefs import CAMERA_INFO, COMPRESSED_IMAGE, IMAGE, MSGDEFS
from model.geometry import pose_vector_to_matrix
from model.sequence import StereoFrame, StereoSequence
from model.trajectory import Trajectory

STAMP0_NS = 1_700_000_000_123_456_789
"""A Unix-epoch header stamp with nanoseconds (float seconds cannot hold it exactly)."""


def random_sequence(frames: int = 8, width: int = 64, height: int = 48, seed: int = 0, with_gt: bool = True,
                    fx: float = 60.0, baseline_m: float = 0.25,
                    rate_hz: float = 10.0) -> tuple[StereoSequence, list[tuple[np.ndarray, np.ndarray]]]:
    """A sequence of random RGB images (exact-comparison friendly) and the images themselves.

    Ground truth: a smooth drive with all six degrees of freedom, ``T_world_cam`` by frame index.
    """
    rng = np.random.default_rng(seed)
    images = [(rng.integers(0, 256, (height, width, 3), dtype=np.uint8),
               rng.integers(0, 256, (height, width, 3), dtype=np.uint8)) for _ in range(frames)]
    calibration = StereoCalibration(fx=fx, fy=fx * 1.01, cx=width / 2 - 0.5, cy=height / 2 + 0.25,
                                    baseline_m=baseline_m, width=width, height=height)
    poses = np.stack([pose_vector_to_matrix([0.01 * i, 0.03 * i, -0.02 * i, 0.2 * i, -0.05 * i, 1.1 * i])
                      for i in range(frames)])
    gt = Trajectory.from_poses(poses, rate_hz=rate_hz) if with_gt else None

    def open_frames():
        for i, (left, right) in enumerate(images):
            yield StereoFrame(i, i / rate_hz, left, right)

    return StereoSequence(calibration, open_frames, frames, gt, "random"), images


def smooth_sequence(frames: int = 6, width: int = 96, height: int = 64, seed: int = 1) -> StereoSequence:
    """A sequence of smooth images (for JPEG, whose error on white noise is large)."""
    import cv2

    rng = np.random.default_rng(seed)
    coarse = rng.random((8, 12, 3)).astype(np.float32)
    base = (cv2.resize(coarse, (width + frames, height), interpolation=cv2.INTER_CUBIC).clip(0, 1) * 255).astype(
        np.uint8)
    calibration = StereoCalibration(fx=80.0, fy=80.0, cx=width / 2, cy=height / 2, baseline_m=0.3, width=width,
                                    height=height)

    def open_frames():
        for i in range(frames):
            left = np.ascontiguousarray(base[:, i:i + width])
            right = np.ascontiguousarray(base[:, max(i - 1, 0):max(i - 1, 0) + width])
            yield StereoFrame(i, i / 10.0, left, right)

    return StereoSequence(calibration, open_frames, frames, None, "smooth")


# --------------------------------------------------------------------------------- hand-made ROS 2 logs


def header(stamp_ns: int, frame_id: str) -> dict:
    return {"stamp": {"sec": stamp_ns // 1_000_000_000, "nanosec": stamp_ns % 1_000_000_000}, "frame_id": frame_id}


def image_msg(stamp_ns: int, frame_id: str, image: np.ndarray, encoding: str = "rgb8") -> dict:
    """A ``sensor_msgs/msg/Image`` dict for an ``(H,W,C)`` or ``(H,W)`` uint8 array (bytes as given)."""
    h, w = image.shape[:2]
    channels = 1 if image.ndim == 2 else image.shape[2]
    return {"header": header(stamp_ns, frame_id), "height": h, "width": w, "encoding": encoding, "is_bigendian": 0,
            "step": w * channels * image.dtype.itemsize, "data": image.tobytes()}


def camera_info_msg(stamp_ns: int, frame_id: str, width: int, height: int, fx: float = 60.0, cx: float = 32.0,
                    cy: float = 24.0, tx: float = 0.0, d: list[float] | None = None) -> dict:
    """A ``sensor_msgs/msg/CameraInfo`` dict with ``P[0,3] = tx`` (pixels)."""
    K = [fx, 0.0, cx, 0.0, fx, cy, 0.0, 0.0, 1.0]
    return {"header": header(stamp_ns, frame_id), "height": height, "width": width, "distortion_model": "plumb_bob",
            "d": d or [0.0] * 5, "k": K, "r": [1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0],
            "p": [fx, 0.0, cx, tx, 0.0, fx, cy, 0.0, 0.0, 0.0, 1.0, 0.0], "binning_x": 0, "binning_y": 0,
            "roi": {"x_offset": 0, "y_offset": 0, "height": 0, "width": 0, "do_rectify": False}}


def write_ros2_log(path: Path, messages: list[tuple[str, str, dict, int]], chunk_size: int = 1 << 20) -> Path:
    """Write ``(topic, schema name, message dict, log time ns)`` with the official ROS 2 writer, in list order."""
    from mcap_ros2.writer import Writer

    with open(path, "wb") as fh:
        writer = Writer(fh, chunk_size=chunk_size)
        schemas: dict[str, Any] = {}
        for topic, schema_name, message, log_time in messages:
            if schema_name not in schemas:
                schemas[schema_name] = writer.register_msgdef(schema_name, MSGDEFS[schema_name])
            writer.write_message(topic, schemas[schema_name], message, log_time=log_time)
        writer.finish()
    return path


def stereo_messages(frames: int = 6, width: int = 64, height: int = 48, right_size: tuple[int, int] | None = None,
                    left_tx: float = 0.0, right_tx: float = -15.0, encoding: str = "rgb8",
                    right_stamps_ns: list[int] | None = None, left_stamps_ns: list[int] | None = None,
                    compressed_format: str | None = None, seed: int = 0) -> list[tuple[str, str, dict, int]]:
    """Messages of a small ROS 2 stereo log (``/cam/left|right/image_raw`` + ``camera_info``).

    ``right_tx`` is ``P_right[0,3]`` in pixels: with fx = 60 the default -15 means a 0.25 m baseline.
    """
    rng = np.random.default_rng(seed)
    rw, rh = right_size or (width, height)
    messages = []
    for i in range(frames):
        t_left = left_stamps_ns[i] if left_stamps_ns else STAMP0_NS + i * 100_000_000
        t_right = right_stamps_ns[i] if right_stamps_ns else t_left
        log_time = STAMP0_NS + i * 100_000_000 + 1_000_000
        for side, stamp, (w, h), tx in (("left", t_left, (width, height), left_tx),
                                        ("right", t_right, (rw, rh), right_tx)):
            channels = 1 if encoding in ("mono8", "mono16", "16UC1") else 3
            dtype = np.uint16 if encoding in ("mono16", "16UC1") else np.uint8
            image = rng.integers(0, 255, (h, w, channels) if channels > 1 else (h, w)).astype(dtype)
            if compressed_format is not None:
                msg = {"header": header(stamp, f"{side}_optical"), "format": compressed_format,
                       "data": b"\x00not-an-image\x00" * 4}
                messages.append((f"/cam/{side}/image_raw/compressed", COMPRESSED_IMAGE, msg, log_time))
            else:
                messages.append((f"/cam/{side}/image_raw", IMAGE, image_msg(stamp, f"{side}_optical", image, encoding),
                                 log_time))
            messages.append((f"/cam/{side}/camera_info", CAMERA_INFO,
                             camera_info_msg(stamp, f"{side}_optical", w, h, tx=tx), log_time))
    return messages


def rewrite_unchunked(source: Path, target: Path) -> Path:
    """Copy an MCAP log into one without chunks, chunk index or summary (as a streaming recorder might)."""
    from mcap.reader import make_reader
    from mcap.writer import Writer

    with open(source, "rb") as src, open(target, "wb") as dst:
        reader = make_reader(src)
        writer = Writer(dst, use_chunking=False, use_summary_offsets=False, use_statistics=False)
        writer.start(profile="ros2", library="tgvo-tests")
        schema_ids: dict[int, int] = {}
        channel_ids: dict[int, int] = {}
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            if schema is not None and schema.id not in schema_ids:
                schema_ids[schema.id] = writer.register_schema(schema.name, schema.encoding, schema.data)
            if channel.id not in channel_ids:
                channel_ids[channel.id] = writer.register_channel(
                    channel.topic, channel.message_encoding, schema_ids.get(channel.schema_id, 0))
            writer.add_message(channel_ids[channel.id], message.log_time, message.data, message.publish_time)
        writer.finish()
    return target
