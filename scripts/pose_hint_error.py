"""How far the pose hints (the classical estimator's steps, ``model.training.pose_hints``) are from the truth.

For each training sequence with ground truth, over the hinted pairs that move (over 5 cm): the mean per-step
translation error (metres) and rotation error (degrees), the mean error of the Euler angles (pitch, yaw, roll in
the camera frame; a bias the network would learn) and the hinted path length over the true one. Reads the hints
from the trainer's cache (``--cache``, as ``tgvo train --cache`` writes them) or estimates them.

    python scripts/pose_hint_error.py --cache DIR --data RUN/data/kitti-like-1000/sequences/00 [--data ...]

The figures need the renderer's ground truth; training does not.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from model.data import open_sequence
from model.geometry import matrix_to_euler, rotation_angle, se3_inverse
from model.training.config import preset
from model.training.data import FrameStore

MOVING_M = 0.05


def hint_errors(hints: np.ndarray, truth: np.ndarray) -> dict:
    """The module doc's figures for one sequence: hints and true steps ``(N,4,4)`` (hints NaN: none)."""
    true_length = np.linalg.norm(truth[:, :3, 3], axis=1)
    used = np.isfinite(hints).all(axis=(1, 2)) & (true_length > MOVING_M)
    error = se3_inverse(truth[used]) @ hints[used]
    euler = np.degrees(matrix_to_euler(hints[used, :3, :3]) - matrix_to_euler(truth[used, :3, :3]))
    return {
        "pairs": int(used.sum()),
        "unhinted": int((~np.isfinite(hints).all(axis=(1, 2))).sum()),
        "translation_error_m": round(float(np.linalg.norm(error[:, :3, 3], axis=1).mean()), 4),
        "rotation_error_deg": round(float(np.degrees(rotation_angle(error[:, :3, :3])).mean()), 4),
        "bias_deg_per_frame": euler.mean(axis=0).round(4).tolist(),
        "length_ratio": round(float(np.linalg.norm(hints[used, :3, 3], axis=1).sum() / true_length[used].sum()), 4),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", action="append", required=True, help="a training sequence (repeatable)")
    parser.add_argument("--cache", type=Path, default=None, help="the trainer's cache folder")
    args = parser.parse_args()
    model = preset("cpu").model
    rows = {}
    for path in args.data:
        sequence = open_sequence(path)
        store = FrameStore.from_sequence(sequence, model.height, model.width, args.cache, with_pose_hints=True)
        if store.T_gt is None:
            raise SystemExit(f"{path}: no ground truth to compare the hints with")
        rows[path] = hint_errors(np.asarray(store.pose_hints), store.T_gt)
        print(json.dumps({path: rows[path]}), flush=True)
    means = {key: np.mean([r[key] for r in rows.values()], axis=0).round(4).tolist()
             for key in ("translation_error_m", "rotation_error_deg", "bias_deg_per_frame", "length_ratio")}
    print(json.dumps({"sequences": len(rows), **{f"mean_{k}": v for k, v in means.items()}}))


if __name__ == "__main__":
    main()
