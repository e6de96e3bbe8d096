"""Small real inputs for the service tests (test helper, not library code).

A textured wall seen by a stereo rig that slides sideways by whole pixels: every image is an exact crop of
one texture, so the classical estimator tracks it and the ground truth is exact. Written in the folder
layout with ``model.data.folder.write_folder_sequence``, zipped with ``zipfile``, or logged as MCAP with
the project's MCAP writer. Also the hostile inputs: a zip-slip archive, a truncated MCAP, a non-MCAP file.
"""

from __future__ import annotations

import zipfile
from pathlib import Path

import cv2
import numpy as np

from model.camera import StereoCalibration
from model.sequence import StereoFrame, StereoSequence
from model.trajectory import Trajectory

FX = 200.0
BASELINE_M = 0.5
DEPTH_M = 10.0
DISPARITY_PX = int(FX * BASELINE_M / DEPTH_M)  # 10 px
STEP_PX = 2  # per frame, i.e. 0.1 m at 10 m depth
STEP_M = STEP_PX * DEPTH_M / FX


def _texture(height: int, width: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    acc = np.zeros((height, width), np.float32)
    for cell, weight in ((24, 1.0), (8, 0.6), (3, 0.35)):
        small = rng.random((height // cell + 2, width // cell + 2)).astype(np.float32)
        acc += weight * cv2.resize(small, (small.shape[1] * cell, small.shape[0] * cell),
                                   interpolation=cv2.INTER_CUBIC)[:height, :width]
    acc = (acc - acc.min()) / max(float(acc.max() - acc.min()), 1e-6)
    gray = (25 + 210 * acc).astype(np.uint8)
    return np.stack([gray, gray[::-1], np.roll(gray, 7, axis=1)], axis=2)


def wall_sequence(frames: int = 8, size: tuple[int, int] = (96, 320), seed: int = 0) -> StereoSequence:
    """A ``frames``-long stereo sequence of ``size`` (H, W) with exact ground truth (T_world_cam, +x slide)."""
    height, width = size
    tex = _texture(height, width + DISPARITY_PX + STEP_PX * frames + 8, seed)
    calib = StereoCalibration(fx=FX, fy=FX, cx=width / 2 - 0.5, cy=height / 2 - 0.5, baseline_m=BASELINE_M,
                              width=width, height=height)
    T = np.repeat(np.eye(4)[None], frames, axis=0)
    T[:, 0, 3] = np.arange(frames) * STEP_M
    gt = Trajectory.from_poses(T)

    def open_frames():
        for i in range(frames):
            x0 = i * STEP_PX
            left = np.ascontiguousarray(tex[:, x0:x0 + width])
            right = np.ascontiguousarray(tex[:, x0 + DISPARITY_PX:x0 + DISPARITY_PX + width])
            yield StereoFrame(index=i, timestamp_s=i / 10.0, left=left, right=right)

    return StereoSequence(calibration=calib, open_frames=open_frames, length=frames, ground_truth=gt,
                          name=f"wall-{seed}")


def folder_sequence(root: Path, frames: int = 8, size: tuple[int, int] = (96, 320), seed: int = 0) -> Path:
    """The folder layout (left/, right/, calibration.json, times.txt, poses.txt) under ``root``."""
    from model.data.folder import write_folder_sequence

    return write_folder_sequence(wall_sequence(frames, size, seed), root)


def zip_folder(folder: Path, archive: Path) -> Path:
    """``folder`` zipped under a top-level folder of the same name."""
    with zipfile.ZipFile(archive, "w", zipfile.ZIP_DEFLATED) as zf:
        for path in sorted(folder.rglob("*")):
            if path.is_file():
                zf.write(path, Path(folder.name) / path.relative_to(folder))
    return archive


def sequence_zip(tmp: Path, frames: int = 8, size: tuple[int, int] = (96, 320), seed: int = 0) -> Path:
    """A zip of a folder-layout sequence with ground truth."""
    folder = folder_sequence(tmp / f"seq-{seed}-{frames}", frames, size, seed)
    return zip_folder(folder, tmp / f"seq-{seed}-{frames}.zip")


def sequence_mcap(path: Path, frames: int = 8, size: tuple[int, int] = (96, 320), seed: int = 0) -> Path:
    """An MCAP log (ROS 2 raw images, CameraInfo, ground-truth poses) written with the project's writer."""
    from model.data.mcap_writer import write_stereo_mcap

    write_stereo_mcap(path, wall_sequence(frames, size, seed), flavour="ros2", encoding="raw",
                      ground_truth_as="pose")
    return path


def zip_slip_archive(path: Path) -> Path:
    """A zip whose entry climbs out of the extraction folder (``../evil.txt``) next to a harmless one."""
    with zipfile.ZipFile(path, "w") as zf:
        zf.writestr("seq/left/000000.png", b"not really a png")
        zf.writestr("../evil.txt", b"outside")
    return path


def truncated_copy(source: Path, target: Path, keep: float = 0.5) -> Path:
    """The first ``keep`` share of ``source``'s bytes (a recorder crash)."""
    data = source.read_bytes()
    target.write_bytes(data[: max(int(len(data) * keep), 16)])
    return target
