"""Where a learned model's drift comes from: per-axis rotation bias, step length, and oracle scores.

For each held-out drive (rendered as ``tgvo bench accuracy`` renders them, from the same cache) the checkpoint's
F2FPE steps ``T_t_t1`` are compared with the ground truth's, frame by frame, on the frames that move (over 5 cm):

* ``bias_deg_per_frame``: the mean error of the Euler angles ``[rx, ry, rz]`` (pitch, yaw, roll in the camera
  frame: x right, y down, z forward), degrees per frame. A constant bias integrates linearly along the drive,
  and 0.01 deg/frame is about 1 deg per 100 m at 1.2 m/frame;
* ``spread_deg_per_frame``: their standard deviation, and ``true_rate_deg_per_frame``: the truth's own mean;
* ``roll_per_m_deg``: the least-squares line of the roll error against the true forward step ``tz``
  (``[intercept deg/frame, slope deg/m]``): a slope with a small intercept is a roll that grows with speed;
* ``length_ratio``: the estimated path length over the true one, and ``length_ratio_by_step``: the same on the
  frames whose true step falls in each of :data:`STEP_BINS_M` (a ratio that falls with speed is a network
  that pulls its steps towards the mean step);
* ``t_err / r_err``: the KITTI metric as the bench scores it, then with every step's rotation replaced by the
  true one (``true_rotations``: what the translations alone cost), with only the yaw kept from the estimate
  (``yaw_only``: what the yaw errors alone cost), with only the roll replaced by the truth (``true_roll``)
  and with every step's length replaced by the true one, its rotation and direction kept (``true_lengths``);
* ``smoothed_steps``: the same metric with every step's error replaced by that error's mean over the W steps
  centred on it, for each W in :data:`SMOOTHING_STEPS` and for the whole drive (``drive``). A step's error is
  its rotation error ``R_true^T R_est`` as Euler angles and its translation error ``t_est - t_true``. What is
  left is the part of the error that W consecutive steps share: a perfect smoother over a window of W steps
  would leave exactly that, since consistency within the window cannot reveal an error the whole window
  shares. Over the whole drive only the constant bias is left. TAPE's window of 3 frames holds 2 steps.

``--mirror-average`` reads each step as the mean of the network's readings of the pair and of the mirrored pair
(``LearnedEstimator(mirror_average=True)``): a bias that flips sign between them cancels in it.

    python scripts/pose_error_breakdown.py --checkpoint default --seeds 1,3,4 [--mirror-average]

The bench's drives (seeds 1, 3, 4) are the test set; choose between checkpoints of one run (its average or its
last iterate, say) on the validation drives, ``--seeds 6,7,8``, which neither training nor the bench uses.

The numbers are diagnostics for docs/accuracy.md (and the README's accuracy section); they need the renderer's ground truth.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from model.evaluation import evaluate
from model.geometry import euler_to_matrix, matrix_to_euler
from model.inference import LearnedEstimator
from model.synthetic.cache import cached_synthetic_sequence
from model.synthetic.presets import preset_calibration
from model.trajectory import Trajectory

MOVING_M = 0.05
YAW, ROLL = 1, 2  # ry: the camera's y axis points down, so yaw is the rotation about it; rz: the optical axis
STEP_BINS_M = (0.05, 0.5, 1.0, 1.5, 3.0)
SMOOTHING_STEPS = (3, 5, 9, 33)


def smoothed_errors(steps_true: np.ndarray, steps_est: np.ndarray, window: int | None) -> np.ndarray:
    """``steps_est (N,4,4)`` with each step's error against ``steps_true (N,4,4)`` averaged over ``window`` steps.

    The error of step k is ``(euler(R_true^T R_est), t_est - t_true)``; its centred mean over ``window`` steps
    (odd; fewer at the drive's ends; ``None``: the whole drive) is put back onto the true step. ``window=1``
    returns the estimate itself.
    """
    if window is not None and (window < 1 or window % 2 == 0):
        raise ValueError(f"the smoothing window must be an odd number of steps, got {window}")
    R_true, R_est = steps_true[:, :3, :3], steps_est[:, :3, :3]
    errors = np.concatenate([matrix_to_euler(np.swapaxes(R_true, 1, 2) @ R_est),
                             steps_est[:, :3, 3] - steps_true[:, :3, 3]], axis=1)
    if window is None:
        mean = np.broadcast_to(errors.mean(axis=0), errors.shape)
    else:
        kernel = np.ones(window)
        counts = np.convolve(np.ones(len(errors)), kernel, mode="same")
        mean = np.stack([np.convolve(errors[:, i], kernel, mode="same") for i in range(6)], axis=1) / counts[:, None]
    out = steps_true.copy()
    out[:, :3, :3] = R_true @ euler_to_matrix(mean[:, :3])
    out[:, :3, 3] = steps_true[:, :3, 3] + mean[:, 3:]
    return out


def _one_axis_from(steps: np.ndarray, euler: np.ndarray, other_euler: np.ndarray, axis: int) -> np.ndarray:
    """A copy of ``steps (N,4,4)`` whose rotations are ``euler (N,3)`` with angle ``axis`` from ``other_euler``."""
    mixed = euler.copy()
    mixed[:, axis] = other_euler[:, axis]
    out = steps.copy()
    out[:, :3, :3] = euler_to_matrix(mixed)
    return out


def breakdown(gt: Trajectory, estimate: Trajectory) -> dict:
    """The module doc's figures for one drive (both trajectories on the same frames)."""
    steps_true, steps_est = gt.relative_motions(), estimate.relative_motions()
    euler_true, euler_est = matrix_to_euler(steps_true[:, :3, :3]), matrix_to_euler(steps_est[:, :3, :3])
    length_true = np.linalg.norm(steps_true[:, :3, 3], axis=1)
    length_est = np.linalg.norm(steps_est[:, :3, 3], axis=1)
    moving = length_true > MOVING_M
    error_deg = np.degrees(euler_est - euler_true)[moving]

    def score(steps: np.ndarray) -> list[float]:
        report = evaluate(gt, Trajectory.from_relative(steps, gt.timestamps_s, gt.frame_indices), alignment="none")
        return [round(report.t_err_pct, 2), round(report.r_err_deg_per_100m, 2)]

    true_rotations = steps_est.copy()
    true_rotations[:, :3, :3] = steps_true[:, :3, :3]
    yaw_only = _one_axis_from(steps_true, euler_true, euler_est, YAW)
    true_roll = _one_axis_from(steps_est, euler_est, euler_true, ROLL)
    true_lengths = steps_est.copy()
    true_lengths[:, :3, 3] *= (length_true / np.maximum(length_est, 1e-9))[:, None]
    forward = steps_true[moving, 2, 3]
    roll_line = np.linalg.lstsq(np.column_stack([np.ones_like(forward), forward]), error_deg[:, ROLL], rcond=None)[0]
    by_step = {}
    for low, high in zip(STEP_BINS_M[:-1], STEP_BINS_M[1:]):
        in_bin = (length_true > low) & (length_true <= high)
        if in_bin.any():
            by_step[f"{low:g}-{high:g} m"] = round(float(length_est[in_bin].sum() / length_true[in_bin].sum()), 3)
    return {
        "bias_deg_per_frame": error_deg.mean(axis=0).round(4).tolist(),
        "spread_deg_per_frame": error_deg.std(axis=0).round(4).tolist(),
        "true_rate_deg_per_frame": np.degrees(euler_true)[moving].mean(axis=0).round(4).tolist(),
        "roll_per_m_deg": roll_line.round(4).tolist(),
        "length_ratio": round(float(length_est[moving].sum() / length_true[moving].sum()), 4),
        "length_ratio_by_step": by_step,
        "t_err_r_err": score(steps_est),
        "true_rotations": score(true_rotations),
        "yaw_only": score(yaw_only),
        "true_roll": score(true_roll),
        "true_lengths": score(true_lengths),
        "smoothed_steps": {**{str(w): score(smoothed_errors(steps_true, steps_est, w)) for w in SMOOTHING_STEPS},
                           "drive": score(smoothed_errors(steps_true, steps_est, None))},
    }


def main() -> None:
    from services.worker.pipeline import default_checkpoint_resolver

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", default="default")
    parser.add_argument("--seeds", default="1,3,4", help="held-out kitti-like seeds")
    parser.add_argument("--frames", type=int, default=800)
    parser.add_argument("--cache-dir", type=Path, default=Path("/tmp/tgvo-cache"))
    parser.add_argument("--mirror-average", action="store_true", help="average with the mirrored pairs' reading")
    args = parser.parse_args()
    checkpoint = default_checkpoint_resolver(args.checkpoint)
    native = preset_calibration("kitti-like")
    size = (round(native.height * 0.5), round(native.width * 0.5))
    rows = {}
    for seed in (int(s) for s in args.seeds.split(",")):
        sequence = cached_synthetic_sequence(args.cache_dir, "kitti-like", seed, args.frames, size, stops="auto",
                                             workers=2)
        result = LearnedEstimator(checkpoint, device="cpu", mirror_average=args.mirror_average).estimate(sequence)
        rows[f"kitti-like seed {seed}"] = breakdown(sequence.ground_truth, result.trajectory)
        print(json.dumps({f"kitti-like seed {seed}": rows[f"kitti-like seed {seed}"]}), flush=True)
    means = {f"mean_{key}": np.mean([r[key] for r in rows.values()], axis=0).round(4).tolist()
             for key in ("bias_deg_per_frame", "roll_per_m_deg", "t_err_r_err", "true_rotations", "true_roll",
                         "true_lengths")}
    means["mean_smoothed_steps"] = {key: np.mean([r["smoothed_steps"][key] for r in rows.values()], axis=0)
                                    .round(4).tolist() for key in next(iter(rows.values()))["smoothed_steps"]}
    print(json.dumps({"checkpoint": str(checkpoint), "mirror_average": args.mirror_average, **means}))


if __name__ == "__main__":
    main()
