"""Accuracy around stops: how far an estimate drifts while the vehicle stands still, and how well it tracks
the frames where it moves.

The stops are read from the ground truth (a consecutive-frame step shorter than ``still_m``); the estimate
is judged on the same frames. These are evaluation tools only: estimators detect stops from the images
(:mod:`model.stationary`), never from ground truth.

* :func:`ground_truth_stops`: maximal runs of still frame pairs, as ``(first, last)`` positions.
* :func:`stop_drift_m`: for each stop, the distance the estimated camera moved between the stop's first and
  last frame, metres.
* :func:`moving_step_error`: mean translation error (metres) of the estimated frame-to-frame motion over the
  pairs where the ground truth moves, and the same relative to the mean true step.
"""

from __future__ import annotations

import numpy as np

from model.trajectory import Trajectory

STILL_M = 1e-3
"""A ground-truth step shorter than this (metres) counts as standing still."""


def _aligned(gt: Trajectory, pred: Trajectory) -> tuple[np.ndarray, np.ndarray]:
    """``T_world_cam`` of the frames both trajectories have, ``(N,4,4)`` each, by increasing frame index."""
    common = np.intersect1d(gt.frame_indices, pred.frame_indices)
    if len(common) < 2:
        raise ValueError("the prediction and the ground truth share fewer than 2 frames")
    return gt.select(common).T_world_cam, pred.select(common).T_world_cam


def _steps(T_world_cam: np.ndarray) -> np.ndarray:
    """Relative motions ``T_t_t1 = inv(T_world_t) @ T_world_t1``, ``(N-1,4,4)``."""
    return np.linalg.inv(T_world_cam[:-1]) @ T_world_cam[1:]


def ground_truth_stops(gt_T_world_cam: np.ndarray, min_frames: int = 5,
                       still_m: float = STILL_M) -> list[tuple[int, int]]:
    """Stops as ``(first, last)`` frame positions (inclusive) of runs of at least ``min_frames`` frames whose
    consecutive ground-truth steps are all shorter than ``still_m`` metres. ``gt_T_world_cam (N,4,4)``."""
    still = np.linalg.norm(_steps(gt_T_world_cam)[:, :3, 3], axis=1) < still_m
    stops, start = [], None
    for k, is_still in enumerate(list(still) + [False]):
        if is_still and start is None:
            start = k
        elif not is_still and start is not None:
            if k - start + 1 >= min_frames:  # pairs start..k-1 cover frames start..k
                stops.append((start, k))
            start = None
    return stops


def stop_drift_m(gt: Trajectory, pred: Trajectory, min_frames: int = 5) -> list[float]:
    """For each ground-truth stop, metres the estimated camera moved from the stop's first to its last frame."""
    T_gt, T_pred = _aligned(gt, pred)
    return [float(np.linalg.norm(T_pred[last, :3, 3] - T_pred[first, :3, 3]))
            for first, last in ground_truth_stops(T_gt, min_frames)]


def moving_step_error(gt: Trajectory, pred: Trajectory, still_m: float = STILL_M) -> dict[str, float]:
    """Translation error of the estimated frame-to-frame motion where the ground truth moves.

    Returns ``{"mean_m", "relative_pct", "pairs"}``: the mean norm of the translation of
    ``inv(T_gt_step) @ T_pred_step`` over moving pairs, that mean relative to the mean true step length, and
    how many pairs were moving.
    """
    T_gt, T_pred = _aligned(gt, pred)
    gt_steps, pred_steps = _steps(T_gt), _steps(T_pred)
    moving = np.linalg.norm(gt_steps[:, :3, 3], axis=1) >= still_m
    if not moving.any():
        return {"mean_m": 0.0, "relative_pct": 0.0, "pairs": 0}
    error = np.linalg.inv(gt_steps[moving]) @ pred_steps[moving]
    mean_error = float(np.linalg.norm(error[:, :3, 3], axis=1).mean())
    mean_step = float(np.linalg.norm(gt_steps[moving, :3, 3], axis=1).mean())
    return {"mean_m": mean_error, "relative_pct": 100.0 * mean_error / mean_step, "pairs": int(moving.sum())}
