"""A textured plane rendered analytically from any camera pose: test images with exactly known depth.

Used by the network, warping and inference tests. The texture is a smooth sum of sinusoids over the
plane's 2-D coordinates, evaluated at each pixel's ray-plane intersection, so every view is rendered
independently (no warping is involved in making the images).
"""

from __future__ import annotations

import numpy as np

from model.camera import StereoCalibration
from model.geometry import make_transform, pose_vector_to_matrix
from model.sequence import StereoFrame, StereoSequence
from model.trajectory import Trajectory

# a plane facing the camera, tilted (normal in world coordinates, offset): n . X = d
PLANE_NORMAL = np.array([0.0, -0.35, -1.0]) / np.linalg.norm([0.0, -0.35, -1.0])
PLANE_OFFSET = -8.0
FREQUENCIES = np.array([[1.3, 0.4], [-0.7, 1.9], [2.9, -2.3], [0.5, 3.7], [4.1, 1.1]])


def calibration(width: int = 160, height: int = 96) -> StereoCalibration:
    return StereoCalibration(fx=0.8 * width, fy=0.8 * width, cx=(width - 1) / 2, cy=(height - 1) / 2,
                             baseline_m=0.5, width=width, height=height)


def render(T_world_cam: np.ndarray, calib: StereoCalibration) -> tuple[np.ndarray, np.ndarray]:
    """RGB image ``(H,W,3)`` float in [0,1] and depth ``(H,W)`` metres of the plane seen from ``T_world_cam``."""
    h, w = calib.height, calib.width
    u, v = np.meshgrid(np.arange(w), np.arange(h))
    rays_cam = np.stack([(u - calib.cx) / calib.fx, (v - calib.cy) / calib.fy, np.ones_like(u, float)], -1)
    R, c = T_world_cam[:3, :3], T_world_cam[:3, 3]
    dirs = rays_cam @ R.T
    s = (PLANE_OFFSET - PLANE_NORMAL @ c) / (dirs @ PLANE_NORMAL)
    points = c + s[..., None] * dirs
    # plane coordinates: two axes orthogonal to the normal
    a = np.cross(PLANE_NORMAL, [0.0, 1.0, 0.0])
    a /= np.linalg.norm(a)
    b = np.cross(PLANE_NORMAL, a)
    uv = np.stack([points @ a, points @ b], -1)
    phases = uv @ FREQUENCIES.T  # (H,W,5)
    base = 0.5 + 0.1 * np.sin(phases).sum(-1)
    rgb = np.stack([base, 0.5 + 0.1 * np.sin(phases[..., :3] * 1.1 + 0.3).sum(-1),
                    0.5 + 0.12 * np.cos(phases[..., 1:4]).sum(-1)], -1)
    return np.clip(rgb, 0.0, 1.0), s


def pose(rx=0.0, ry=0.0, rz=0.0, tx=0.0, ty=0.0, tz=0.0) -> np.ndarray:
    """4x4 transform from a pose vector (radians, metres)."""
    return pose_vector_to_matrix(np.array([rx, ry, rz, tx, ty, tz], float))


def sequence(frames: int = 8, width: int = 160, height: int = 96, step_m: float = 0.3, yaw_rad: float = 0.01,
             name: str = "plane") -> StereoSequence:
    """A stereo sequence driving towards the plane with a slight turn, with ground truth."""
    calib = calibration(width, height)
    step = pose(ry=yaw_rad, tz=step_m)
    poses = [np.eye(4)]
    for _ in range(frames - 1):
        poses.append(poses[-1] @ step)
    T_left_right = make_transform(np.eye(3), [calib.baseline_m, 0.0, 0.0])

    def open_frames():
        for i, T in enumerate(poses):
            left, _ = render(T, calib)
            right, _ = render(T @ T_left_right, calib)
            yield StereoFrame(i, i / 10.0, (left * 255 + 0.5).astype(np.uint8), (right * 255 + 0.5).astype(np.uint8))

    gt = Trajectory.from_poses(np.stack(poses))
    return StereoSequence(calib, open_frames, frames, gt, name)
