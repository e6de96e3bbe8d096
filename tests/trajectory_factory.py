"""Synthetic camera trajectories for the evaluation, plot and CLI tests (no data files needed).

All poses are ``T_world_cam`` in KITTI camera axes (x right, y down, z forward); a car-like camera drives
along its z axis and turns about its y axis.
"""

from __future__ import annotations

import numpy as np

from model.geometry import euler_to_matrix, make_transform
from model.trajectory import Trajectory


def straight_line(n_frames: int, step_m: float = 1.0) -> Trajectory:
    """A camera driving straight along world z, ``step_m`` metres per frame, first pose at the identity."""
    t = np.zeros((n_frames, 3))
    t[:, 2] = np.arange(n_frames) * step_m
    return Trajectory.from_poses(make_transform(np.broadcast_to(np.eye(3), (n_frames, 3, 3)), t))


def drive(n_frames: int, step_m: float = 1.0, seed: int = 0) -> Trajectory:
    """A smooth random drive on a gently undulating plane: yaw turns, small pitch and roll, first pose at I."""
    rng = np.random.default_rng(seed)
    turn = np.convolve(rng.normal(0.0, 0.02, n_frames + 40), np.ones(40) / 40, mode="same")[20:20 + n_frames]
    yaw = np.cumsum(turn)
    pitch = 0.01 * np.sin(np.arange(n_frames) / 37.0)
    roll = 0.005 * np.sin(np.arange(n_frames) / 23.0)
    R = euler_to_matrix(np.stack([pitch, yaw, roll], axis=1))
    forward = R[:, :, 2] * step_m
    t = np.concatenate([np.zeros((1, 3)), np.cumsum(forward[:-1], axis=0)])
    T = make_transform(R, t)
    T = np.linalg.inv(T[0]) @ T
    return Trajectory.from_poses(T)


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    """A uniformly random rotation (3,3)."""
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    x, y, z, w = q
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def similarity_applied(trajectory: Trajectory, R: np.ndarray, t: np.ndarray, s: float) -> Trajectory:
    """``trajectory`` seen from another world frame with scale: rotations ``R @ R_i``, positions ``s R p_i + t``."""
    T = trajectory.T_world_cam.copy()
    T[:, :3, :3] = R @ T[:, :3, :3]
    T[:, :3, 3] = s * trajectory.positions @ R.T + t
    return Trajectory(T, trajectory.timestamps_s, trajectory.frame_indices)
