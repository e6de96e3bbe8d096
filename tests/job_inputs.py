"""Small, exact stereo inputs for the pipeline and ``tgvo run`` tests (test helper, not library code).

The scene is one textured wall facing the camera at ``WALL_DEPTH_M``; the camera slides to the right along
its x axis by ``STEP_M`` per frame. With the numbers below every image shift is a whole pixel count, so the
images are exact crops of one texture: the right view is the left one ``DISPARITY_PX`` further along,
frame ``i`` is frame 0 moved ``i * SHIFT_PX`` along. Ground truth is known exactly.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

from model.camera import StereoCalibration
from model.trajectory import Trajectory, write_kitti

WIDTH, HEIGHT = 160, 96
FX = 200.0
BASELINE_M = 0.5
WALL_DEPTH_M = 10.0
STEP_M = 0.1
DISPARITY_PX = int(FX * BASELINE_M / WALL_DEPTH_M)  # 10
SHIFT_PX = int(round(FX * STEP_M / WALL_DEPTH_M))   # 2


def calibration() -> StereoCalibration:
    return StereoCalibration(fx=FX, fy=FX, cx=WIDTH / 2 - 0.5, cy=HEIGHT / 2 - 0.5, baseline_m=BASELINE_M,
                             width=WIDTH, height=HEIGHT)


def texture(width: int, seed: int = 0) -> np.ndarray:
    """Multi-scale noise ``(HEIGHT, width, 3)`` uint8 RGB, rich enough for corner tracking."""
    rng = np.random.default_rng(seed)
    acc = np.zeros((HEIGHT, width), np.float32)
    for cell, weight in ((16, 1.0), (6, 0.7), (2, 0.4)):
        coarse = rng.random((HEIGHT // cell + 2, width // cell + 2)).astype(np.float32)
        acc += weight * cv2.resize(coarse, (coarse.shape[1] * cell, coarse.shape[0] * cell),
                                   interpolation=cv2.INTER_CUBIC)[:HEIGHT, :width]
    acc = (acc - acc.min()) / (acc.max() - acc.min())
    gray = (20 + 215 * acc).astype(np.uint8)
    return np.stack([gray, (gray * 0.9).astype(np.uint8), gray[:, ::-1]], axis=2)


def ground_truth(frames: int) -> Trajectory:
    """``T_world_cam`` of the left camera: a slide of STEP_M per frame along +x, 10 Hz."""
    T = np.repeat(np.eye(4)[None], frames, axis=0)
    T[:, 0, 3] = np.arange(frames) * STEP_M
    return Trajectory.from_poses(T)


def stereo_images(frames: int, seed: int = 0) -> list[tuple[np.ndarray, np.ndarray]]:
    """``(left, right)`` RGB images of every frame."""
    tex = texture(WIDTH + DISPARITY_PX + SHIFT_PX * frames + 4, seed)
    out = []
    for i in range(frames):
        x0 = i * SHIFT_PX
        out.append((tex[:, x0:x0 + WIDTH].copy(), tex[:, x0 + DISPARITY_PX:x0 + DISPARITY_PX + WIDTH].copy()))
    return out


def write_folder_input(root: Path, frames: int = 12, with_ground_truth: bool = True, seed: int = 0) -> Path:
    """Write the folder layout (left/, right/, calibration.json, times.txt, optional poses.txt) under ``root``."""
    for side in ("left", "right"):
        (root / side).mkdir(parents=True, exist_ok=True)
    for i, (left, right) in enumerate(stereo_images(frames, seed)):
        cv2.imwrite(str(root / "left" / f"{i:06d}.png"), left[:, :, ::-1])
        cv2.imwrite(str(root / "right" / f"{i:06d}.png"), right[:, :, ::-1])
    c = calibration()
    (root / "calibration.json").write_text(json.dumps(
        {"fx": c.fx, "fy": c.fy, "cx": c.cx, "cy": c.cy, "baseline": c.baseline_m}))
    (root / "times.txt").write_text("".join(f"{i / 10:.6f}\n" for i in range(frames)))
    if with_ground_truth:
        write_kitti(ground_truth(frames), root / "poses.txt")
    return root


def write_tiny_checkpoint(path: Path, seed: int = 0) -> Path:
    """An untrained learned model at 64x128 (the ``cpu`` preset, no TAPE): real weights, fast to run."""
    import torch

    from model.checkpoint import save_checkpoint
    from model.networks.framework import VOFramework
    from model.training.config import preset

    config = preset("cpu")
    config = config.model_copy(update={"model": config.model.model_copy(update={"height": 64, "width": 128,
                                                                                 "tape": False})})
    torch.manual_seed(seed)
    save_checkpoint(path, VOFramework(config.model, ("depth", "pose")), config)
    return path


def write_mcap_input(path: Path, frames: int = 10, with_ground_truth: bool = True) -> Path:
    """The same wall scene as a ROS 2 MCAP log (raw rgb8 images, CameraInfo, ground truth as PoseStamped)."""
    from model.data.mcap_writer import write_stereo_mcap
    from model.sequence import StereoFrame, StereoSequence

    images = stereo_images(frames)

    def open_frames():
        for i, (left, right) in enumerate(images):
            yield StereoFrame(i, 100.0 + i / 10.0, left, right)

    gt = ground_truth(frames)
    gt = Trajectory(gt.T_world_cam, 100.0 + gt.timestamps_s, gt.frame_indices)
    sequence = StereoSequence(calibration(), open_frames, length=frames,
                              ground_truth=gt if with_ground_truth else None, name="wall")
    write_stereo_mcap(path, sequence, ground_truth_as="pose" if with_ground_truth else None)
    return path
