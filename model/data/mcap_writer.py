"""Writing MCAP logs: estimated trajectories to view in Foxglove, and stereo logs.

* :func:`write_trajectory_mcap` writes a trajectory so it opens in Foxglove beside the input log: every
  message is stamped with the source image's header stamp; a ``nav_msgs/msg/Path`` of the whole trajectory,
  one ``geometry_msgs/msg/PoseStamped`` per frame and ``/tf`` from ``map`` to a child frame of our own
  (``tgvo_camera``, which cannot clash with the input's frames), and the same for the ground truth when known.
* :func:`write_stereo_mcap` writes a :class:`~model.sequence.StereoSequence` as a stereo log the way a
  robot records one (ROS 2 ``sensor_msgs`` or Foxglove protobuf messages, raw or JPEG/PNG images, CameraInfo,
  ground truth as pose, odometry or tf), with hooks to drop images, jitter stamps or distort the calibration,
  for tests, the ingest benchmark and ``tgvo synth --format mcap``.

Both write through a temporary file renamed into place, so a reader never sees half a log.
"""

from __future__ import annotations

import os
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np

from model.atomic import atomic_output
from model.data import ros2_msgdefs as defs
from model.errors import InputError
from model.geometry import matrix_to_quaternion, project_to_rotation, se3_inverse
from model.sequence import StereoSequence
from model.trajectory import Trajectory

T_ROS_OPTICAL = np.array([[0.0, 0.0, 1.0, 0.0], [-1.0, 0.0, 0.0, 0.0], [0.0, -1.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]])
"""Maps points from a camera-convention world (x right, y down, z forward) to ROS axes (x forward, y left,
z up): a trajectory that starts at the identity then drives along +x on a z-up ground in Foxglove."""

FLAVOURS = ("ros2", "foxglove")
IMAGE_ENCODINGS = ("raw", "jpeg", "png")
GROUND_TRUTH_FORMS = ("pose", "odometry", "tf")


# ------------------------------------------------------------------------------------------- helpers


def _split_ns(stamp_ns: int) -> tuple[int, int]:
    stamp_ns = int(stamp_ns)
    return stamp_ns // 1_000_000_000, stamp_ns % 1_000_000_000


def _quaternion(T: np.ndarray) -> np.ndarray:
    return matrix_to_quaternion(project_to_rotation(T[:3, :3]))


class _Ros2Output:
    """A ``mcap_ros2`` writer that registers each schema of :data:`ros2_msgdefs.MSGDEFS` on first use."""

    def __init__(self, fh: Any, chunk_size: int, compression: str) -> None:
        from mcap.writer import CompressionType
        from mcap_ros2.writer import Writer

        self._writer = Writer(fh, chunk_size=chunk_size, compression=CompressionType[compression.upper()])
        self._schemas: dict[str, Any] = {}

    def write(self, topic: str, schema_name: str, message: dict, log_time_ns: int) -> None:
        schema = self._schemas.get(schema_name)
        if schema is None:
            schema = self._schemas[schema_name] = self._writer.register_msgdef(schema_name, defs.MSGDEFS[schema_name])
        self._writer.write_message(topic, schema, message, log_time=int(log_time_ns), publish_time=int(log_time_ns))

    def finish(self) -> None:
        self._writer.finish()


class _FoxgloveOutput:
    """A ``mcap_protobuf`` writer for Foxglove schema messages."""

    def __init__(self, fh: Any, chunk_size: int, compression: str) -> None:
        from mcap.writer import CompressionType
        from mcap_protobuf.writer import Writer

        self._writer = Writer(fh, chunk_size=chunk_size, compression=CompressionType[compression.upper()])

    def write(self, topic: str, message: Any, log_time_ns: int) -> None:
        self._writer.write_message(topic, message, log_time=int(log_time_ns), publish_time=int(log_time_ns))

    def finish(self) -> None:
        self._writer.finish()


def _ros_header(stamp_ns: int, frame_id: str) -> dict:
    sec, nanosec = _split_ns(stamp_ns)
    return {"stamp": {"sec": sec, "nanosec": nanosec}, "frame_id": frame_id}


def _ros_pose(T: np.ndarray) -> dict:
    q = _quaternion(T)
    return {"position": {"x": float(T[0, 3]), "y": float(T[1, 3]), "z": float(T[2, 3])},
            "orientation": {"x": float(q[0]), "y": float(q[1]), "z": float(q[2]), "w": float(q[3])}}


def _ros_transform(stamp_ns: int, parent: str, child: str, T: np.ndarray) -> dict:
    q = _quaternion(T)
    return {"header": _ros_header(stamp_ns, parent), "child_frame_id": child,
            "transform": {"translation": {"x": float(T[0, 3]), "y": float(T[1, 3]), "z": float(T[2, 3])},
                          "rotation": {"x": float(q[0]), "y": float(q[1]), "z": float(q[2]), "w": float(q[3])}}}


# --------------------------------------------------------------------------------------- trajectory


def write_trajectory_mcap(path: str | os.PathLike, trajectory: Trajectory, *, ground_truth: Trajectory | None = None,
                          stamps_ns: np.ndarray | None = None, frame_id: str = "map",
                          child_frame_id: str = "tgvo_camera", gt_child_frame_id: str = "tgvo_ground_truth",
                          topic_prefix: str = "/tgvo", T_map_world: np.ndarray | None = None,
                          anchor_to_ground_truth: bool = True, chunk_size: int = 1 << 20,
                          compression: str = "zstd") -> dict[str, Any]:
    """Write a trajectory (and its ground truth) as a ROS 2 MCAP for Foxglove.

    Topics: ``{prefix}/path`` (``nav_msgs/msg/Path``, the whole trajectory, once at the first stamp),
    ``{prefix}/pose`` (``geometry_msgs/msg/PoseStamped`` per frame) and ``/tf`` (``tf2_msgs/msg/TFMessage``,
    ``frame_id -> child_frame_id`` per frame); with ground truth also ``{prefix}/ground_truth/path``,
    ``{prefix}/ground_truth/pose`` and ``/tf`` ``frame_id -> gt_child_frame_id``.

    Args:
        path: the output ``.mcap`` (written atomically).
        trajectory: ``T_world_cam`` of the left camera; its ``timestamps_s`` are the source images' header stamps.
        ground_truth: ``T_world_cam`` of the ground truth (by frame index), drawn beside the estimate.
        stamps_ns: exact integer header stamps ``(N,)`` per trajectory pose (float seconds lose ~100 ns at
            Unix-epoch magnitudes); default ``round(timestamps_s * 1e9)``.
        frame_id: the fixed frame everything is expressed in.
        child_frame_id, gt_child_frame_id: the new moving frames for ``/tf``.
        T_map_world: maps the trajectories' world frame into ``frame_id``. Default: identity when
            ground truth is given (its world is taken to be the input log's ``frame_id``), else
            :data:`T_ROS_OPTICAL` so that a camera-frame trajectory lies on Foxglove's z-up ground.
        anchor_to_ground_truth: move the estimate rigidly onto the ground truth's pose at their first common
            frame index, so both start together.

    Returns:
        ``{"path", "poses", "ground_truth_poses", "topics"}``.
    """
    path = Path(path)
    n = len(trajectory)
    if n == 0:
        raise InputError("cannot write an empty trajectory", code="bad_trajectory")
    stamps = (np.rint(trajectory.timestamps_s * 1e9).astype(np.int64) if stamps_ns is None
              else np.asarray(stamps_ns, dtype=np.int64).reshape(-1))
    if len(stamps) != n:
        raise ValueError(f"stamps_ns has {len(stamps)} entries for {n} poses")
    M = np.asarray(T_map_world, dtype=np.float64) if T_map_world is not None else (
        np.eye(4) if ground_truth is not None else T_ROS_OPTICAL)
    anchor = np.eye(4)
    if ground_truth is not None and anchor_to_ground_truth:
        common = np.intersect1d(trajectory.frame_indices, ground_truth.frame_indices)
        if len(common):
            k = common[0]
            T_gt = ground_truth.T_world_cam[np.searchsorted(ground_truth.frame_indices, k)]
            T_est = trajectory.T_world_cam[np.searchsorted(trajectory.frame_indices, k)]
            anchor = T_gt @ se3_inverse(T_est)
    estimate = M @ anchor @ trajectory.T_world_cam
    gt_poses = None if ground_truth is None else M @ ground_truth.T_world_cam
    gt_stamps = None if ground_truth is None else np.rint(ground_truth.timestamps_s * 1e9).astype(np.int64)
    prefix = topic_prefix.rstrip("/")
    topics = {"path": f"{prefix}/path", "pose": f"{prefix}/pose", "tf": "/tf"}
    if ground_truth is not None:
        topics.update(gt_path=f"{prefix}/ground_truth/path", gt_pose=f"{prefix}/ground_truth/pose")

    # (stamp, order, topic, schema, message): written in stamp order so the chunk index seeks well.
    events: list[tuple[int, int, str, str, dict]] = []

    def add_series(poses: np.ndarray, series_stamps: np.ndarray, path_topic: str, pose_topic: str, child: str,
                   order: int) -> None:
        pose_msgs = [{"header": _ros_header(s, frame_id), "pose": _ros_pose(T)} for s, T in zip(series_stamps, poses)]
        events.append((int(series_stamps[0]), order, path_topic, defs.PATH,
                       {"header": _ros_header(series_stamps[-1], frame_id), "poses": pose_msgs}))
        for s, T, msg in zip(series_stamps, poses, pose_msgs):
            events.append((int(s), order + 1, pose_topic, defs.POSE_STAMPED, msg))
            events.append((int(s), order + 2, "/tf", defs.TF_MESSAGE,
                           {"transforms": [_ros_transform(s, frame_id, child, T)]}))

    add_series(estimate, stamps, topics["path"], topics["pose"], child_frame_id, 0)
    if gt_poses is not None and len(gt_poses):
        add_series(gt_poses, gt_stamps, topics["gt_path"], topics["gt_pose"], gt_child_frame_id, 3)
    events.sort(key=lambda e: (e[0], e[1]))
    with atomic_output(path) as tmp, open(tmp, "wb") as fh:
        out = _Ros2Output(fh, chunk_size, compression)
        for stamp, _, topic, schema, message in events:
            out.write(topic, schema, message, stamp)
        out.finish()
    return {"path": str(path), "poses": n, "ground_truth_poses": 0 if gt_poses is None else len(gt_poses),
            "topics": topics}


# ------------------------------------------------------------------------------------------- stereo


def _per_frame(value: float | np.ndarray, n_or_none: int | None, name: str):
    """A per-frame lookup for a scalar or an array of seconds."""
    if np.isscalar(value):
        scalar = float(value)
        return lambda i: scalar
    arr = np.asarray(value, dtype=np.float64).reshape(-1)
    if n_or_none is not None and len(arr) < n_or_none:
        raise ValueError(f"{name} has {len(arr)} entries for {n_or_none} frames")
    return lambda i: float(arr[i])


def _frame_name(topic_prefix: str) -> str:
    return topic_prefix.strip("/").replace("/", "_") or "stereo"


def write_stereo_mcap(path: str | os.PathLike, sequence: StereoSequence, *, flavour: str = "ros2",
                      encoding: str = "raw", raw_encoding: str = "rgb8", topic_prefix: str = "/stereo",
                      ground_truth_as: str | None = "pose", T_body_cam: np.ndarray | None = None,
                      world_frame: str = "map", body_frame: str = "base_link", left_tx_px: float = 0.0,
                      distortion: Iterable[float] | None = None, write_calibration: bool = True,
                      write_right: bool = True, static_tf: bool = True, drop_left: Iterable[int] = (),
                      drop_right: Iterable[int] = (), right_stamp_offset_s: float | np.ndarray = 0.0,
                      log_latency_s: float | np.ndarray = 0.0, stamp_origin_ns: int = 0, max_frames: int | None = None,
                      chunk_size: int = 1 << 20, compression: str = "zstd", jpeg_quality: int = 95,
                      row_padding: int = 0, progress: bool = False) -> dict[str, Any]:
    """Write ``sequence`` as a stereo MCAP log.

    Topics (``P = topic_prefix``): ``P/left/image_raw`` and ``P/right/image_raw`` (``.../compressed`` for
    JPEG/PNG), ``P/left/camera_info`` and ``P/right/camera_info``; ground truth on ``/ground_truth/pose``,
    ``/ground_truth/odom`` or ``/tf``; ``/tf_static`` with ``body -> left optical`` (when ``T_body_cam`` is
    given) and ``left optical -> right optical``. The optical frames are ``<P>_left_optical_frame`` and
    ``<P>_right_optical_frame``.

    Args:
        path: the output file (written atomically).
        sequence: frames to write; their ``timestamp_s`` become header stamps (``+ stamp_origin_ns``).
        flavour: ``"ros2"`` (sensor_msgs, cdr) or ``"foxglove"`` (foxglove.RawImage / CompressedImage /
            CameraCalibration / PoseInFrame / Odometry / FrameTransforms, protobuf).
        encoding: ``"raw"`` (pixels as ``raw_encoding``: rgb8, bgr8 or mono8), ``"jpeg"`` or ``"png"``.
        ground_truth_as: how ``sequence.ground_truth`` is published: ``"pose"``, ``"odometry"``, ``"tf"`` or None.
        T_body_cam: ``(4,4)`` maps left-camera points into a body frame (vehicle/IMU); when given, the ground
            truth locates ``body_frame`` (``T_world_body = T_world_cam @ inv(T_body_cam)``) and ``/tf_static``
            carries ``body_frame -> left optical``.
        left_tx_px: ``P_left[0,3]`` (pixels): nonzero writes P relative to a reference camera, as some
            converters do; ``P_right[0,3] = left_tx_px - fx * baseline``.
        distortion: plumb_bob coefficients for both CameraInfo ``d`` (the images are written unchanged).
        write_calibration, write_right, static_tf: leave out the calibration topics / the right camera / /tf_static.
        drop_left, drop_right: positions (0-based, in iteration order) of images to leave out.
        right_stamp_offset_s: added to the right header stamps (a scalar or one value per position).
        log_latency_s: added to the log time of every message of a frame (scalar or per position).
        max_frames: write at most this many frames.
        chunk_size, compression: MCAP chunking (``"zstd"``, ``"lz4"`` or ``"none"``).
        row_padding: bytes appended to each raw image row (``step = width * channels + row_padding``).

    Returns:
        ``{"path", "frames", "left_images", "right_images", "ground_truth_messages", "topics",
        "optical_frames", "frame_indices"}``.
    """
    import cv2

    if flavour not in FLAVOURS:
        raise ValueError(f"flavour must be one of {FLAVOURS}, got {flavour!r}")
    if encoding not in IMAGE_ENCODINGS:
        raise ValueError(f"encoding must be one of {IMAGE_ENCODINGS}, got {encoding!r}")
    if raw_encoding not in ("rgb8", "bgr8", "mono8"):
        raise ValueError(f"raw_encoding must be rgb8, bgr8 or mono8, got {raw_encoding!r}")
    if ground_truth_as is not None and ground_truth_as not in GROUND_TRUTH_FORMS:
        raise ValueError(f"ground_truth_as must be one of {GROUND_TRUTH_FORMS} or None, got {ground_truth_as!r}")
    path = Path(path)
    cal = sequence.calibration
    name = _frame_name(topic_prefix)
    prefix = topic_prefix.rstrip("/")
    frames = {"left": f"{name}_left_optical_frame", "right": f"{name}_right_optical_frame",
              "world": world_frame, "body": body_frame if T_body_cam is not None else f"{name}_left_optical_frame"}
    image_suffix = "image_raw" if encoding == "raw" else "image_raw/compressed"
    topics = {"left": f"{prefix}/left/{image_suffix}", "right": f"{prefix}/right/{image_suffix}",
              "left_info": f"{prefix}/left/camera_info", "right_info": f"{prefix}/right/camera_info"}
    gt_topics = {"pose": "/ground_truth/pose", "odometry": "/ground_truth/odom", "tf": "/tf", None: None}
    gt_topic = gt_topics[ground_truth_as]
    if sequence.ground_truth is None:
        gt_topic = None
    topics["ground_truth"] = gt_topic
    drops = {"left": set(int(i) for i in drop_left), "right": set(int(i) for i in drop_right)}
    right_offset = _per_frame(right_stamp_offset_s, None, "right_stamp_offset_s")
    latency = _per_frame(log_latency_s, None, "log_latency_s")
    K = cal.K
    D = np.zeros(5) if distortion is None else np.asarray(list(distortion), dtype=np.float64)
    P = {"left": np.hstack([K, [[left_tx_px], [0.0], [0.0]]]),
         "right": np.hstack([K, [[left_tx_px - cal.fx * cal.baseline_m], [0.0], [0.0]]])}
    gt_by_index: dict[int, np.ndarray] = {}
    if gt_topic is not None:
        T_cam_body = np.eye(4) if T_body_cam is None else se3_inverse(np.asarray(T_body_cam, dtype=np.float64))
        for idx, T in zip(sequence.ground_truth.frame_indices, sequence.ground_truth.T_world_cam):
            gt_by_index[int(idx)] = T @ T_cam_body  # T_world_body
    channels = {"rgb8": 3, "bgr8": 3, "mono8": 1}[raw_encoding]
    fox = flavour == "foxglove"
    if fox:
        from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
        from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
        from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
        from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
        from foxglove_schemas_protobuf.Odometry_pb2 import Odometry
        from foxglove_schemas_protobuf.Pose_pb2 import Pose
        from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame
        from foxglove_schemas_protobuf.Quaternion_pb2 import Quaternion
        from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
        from foxglove_schemas_protobuf.Vector3_pb2 import Vector3
        from google.protobuf.timestamp_pb2 import Timestamp

        def fox_stamp(ns: int) -> Any:
            sec, nanos = _split_ns(ns)
            return Timestamp(seconds=sec, nanos=nanos)

        def fox_pose(T: np.ndarray) -> Any:
            q = _quaternion(T)
            return Pose(position=Vector3(x=T[0, 3], y=T[1, 3], z=T[2, 3]),
                        orientation=Quaternion(x=q[0], y=q[1], z=q[2], w=q[3]))

        def fox_transform(ns: int, parent: str, child: str, T: np.ndarray) -> Any:
            q = _quaternion(T)
            return FrameTransform(timestamp=fox_stamp(ns), parent_frame_id=parent, child_frame_id=child,
                                  translation=Vector3(x=T[0, 3], y=T[1, 3], z=T[2, 3]),
                                  rotation=Quaternion(x=q[0], y=q[1], z=q[2], w=q[3]))

    def encode_pixels(rgb: np.ndarray) -> tuple[bytes, int, str]:
        """``(payload, step, encoding or format)`` for one RGB image."""
        if encoding == "raw":
            if raw_encoding == "rgb8":
                pixels = rgb
            elif raw_encoding == "bgr8":
                pixels = cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)
            else:
                pixels = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
            pixels = pixels.reshape(rgb.shape[0], -1)
            if row_padding:
                pixels = np.hstack([pixels, np.zeros((pixels.shape[0], row_padding), np.uint8)])
            return np.ascontiguousarray(pixels).tobytes(), rgb.shape[1] * channels + row_padding, raw_encoding
        params = [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)] if encoding == "jpeg" else []
        ok, buf = cv2.imencode(".jpg" if encoding == "jpeg" else ".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), params)
        if not ok:
            raise RuntimeError(f"OpenCV could not encode a {encoding} image")
        fmt = encoding if fox else f"rgb8; {encoding} compressed bgr8"
        return buf.tobytes(), 0, fmt

    counts = {"left": 0, "right": 0, "ground_truth": 0}
    frame_ids: list[int] = []
    sides = ("left", "right") if write_right else ("left",)
    with atomic_output(path) as tmp, open(tmp, "wb") as fh:
        out: Any = (_FoxgloveOutput if fox else _Ros2Output)(fh, chunk_size, compression)

        def write_tf(topic: str, transforms: list[tuple[int, str, str, np.ndarray]], log_time: int) -> None:
            if fox:
                out.write(topic, FrameTransforms(transforms=[fox_transform(*t) for t in transforms]), log_time)
            else:
                out.write(topic, defs.TF_MESSAGE, {"transforms": [_ros_transform(*t) for t in transforms]}, log_time)

        iterator = iter(sequence)
        if progress:
            from tqdm import tqdm

            iterator = tqdm(iterator, total=sequence.length, desc=f"writing {path.name}", unit="frame")
        for position, frame in enumerate(iterator):
            if max_frames is not None and position >= max_frames:
                break
            left_ns = int(stamp_origin_ns) + int(round(frame.timestamp_s * 1e9))
            stamps = {"left": left_ns, "right": left_ns + int(round(right_offset(position) * 1e9))}
            log_time = left_ns + int(round(latency(position) * 1e9))
            if position == 0 and static_tf:
                static = []
                if T_body_cam is not None:
                    static.append((left_ns, frames["body"], frames["left"], np.asarray(T_body_cam, np.float64)))
                if write_right:
                    static.append((left_ns, frames["left"], frames["right"], cal.T_left_right))
                if static:
                    write_tf("/tf_static", static, log_time)
            for side in sides:
                if position in drops[side]:
                    continue
                image = frame.left if side == "left" else frame.right
                payload, step, enc = encode_pixels(image)
                h, w = image.shape[:2]
                stamp = stamps[side]
                if fox:
                    if encoding == "raw":
                        msg = RawImage(timestamp=fox_stamp(stamp), frame_id=frames[side], width=w, height=h,
                                       encoding=enc, step=step, data=payload)
                    else:
                        msg = CompressedImage(timestamp=fox_stamp(stamp), frame_id=frames[side], data=payload,
                                              format=enc)
                    out.write(topics[side], msg, log_time)
                else:
                    if encoding == "raw":
                        out.write(topics[side], defs.IMAGE,
                                  {"header": _ros_header(stamp, frames[side]), "height": h, "width": w,
                                   "encoding": enc, "is_bigendian": 0, "step": step, "data": payload}, log_time)
                    else:
                        out.write(topics[side], defs.COMPRESSED_IMAGE,
                                  {"header": _ros_header(stamp, frames[side]), "format": enc, "data": payload},
                                  log_time)
                counts[side] += 1
                if write_calibration:
                    if fox:
                        out.write(topics[f"{side}_info"], CameraCalibration(
                            timestamp=fox_stamp(stamp), frame_id=frames[side], width=w, height=h,
                            distortion_model="plumb_bob", D=D.tolist(), K=K.reshape(-1).tolist(),
                            R=np.eye(3).reshape(-1).tolist(), P=P[side].reshape(-1).tolist()), log_time)
                    else:
                        out.write(topics[f"{side}_info"], defs.CAMERA_INFO, {
                            "header": _ros_header(stamp, frames[side]), "height": h, "width": w,
                            "distortion_model": "plumb_bob", "d": D.tolist(), "k": K.reshape(-1).tolist(),
                            "r": np.eye(3).reshape(-1).tolist(), "p": P[side].reshape(-1).tolist(),
                            "binning_x": 0, "binning_y": 0,
                            "roi": {"x_offset": 0, "y_offset": 0, "height": 0, "width": 0, "do_rectify": False}},
                            log_time)
            T_world_body = gt_by_index.get(int(frame.index))
            if gt_topic is not None and T_world_body is not None:
                if ground_truth_as == "tf":
                    write_tf("/tf", [(left_ns, frames["world"], frames["body"], T_world_body)], log_time)
                elif fox:
                    if ground_truth_as == "pose":
                        msg = PoseInFrame(timestamp=fox_stamp(left_ns), frame_id=frames["world"],
                                          pose=fox_pose(T_world_body))
                    else:
                        msg = Odometry(timestamp=fox_stamp(left_ns), frame_id=frames["world"],
                                       body_frame_id=frames["body"], pose=fox_pose(T_world_body))
                    out.write(gt_topic, msg, log_time)
                elif ground_truth_as == "pose":
                    out.write(gt_topic, defs.POSE_STAMPED, {"header": _ros_header(left_ns, frames["world"]),
                                                            "pose": _ros_pose(T_world_body)}, log_time)
                else:
                    out.write(gt_topic, defs.ODOMETRY, {
                        "header": _ros_header(left_ns, frames["world"]), "child_frame_id": frames["body"],
                        "pose": {"pose": _ros_pose(T_world_body), "covariance": [0.0] * 36},
                        "twist": {"twist": {"linear": {"x": 0.0, "y": 0.0, "z": 0.0},
                                            "angular": {"x": 0.0, "y": 0.0, "z": 0.0}},
                                  "covariance": [0.0] * 36}}, log_time)
                counts["ground_truth"] += 1
            frame_ids.append(int(frame.index))
        out.finish()
    return {"path": str(path), "frames": len(frame_ids), "left_images": counts["left"],
            "right_images": counts["right"], "ground_truth_messages": counts["ground_truth"], "topics": topics,
            "optical_frames": [frames["left"], frames["right"]], "frame_indices": frame_ids}
