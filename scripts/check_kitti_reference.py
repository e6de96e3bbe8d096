"""Evaluate the published reference predictions on KITTI 09 and 10 in every alignment mode; print a table.

Usage: python scripts/check_kitti_reference.py [REFERENCE_DIR]

REFERENCE_DIR (default /work/shared/reference/kitti_odometry) holds ``poses/09.txt``, ``poses/10.txt`` and
``published_predictions/example_0|example_1/{09,10}.txt``. Those files are KITTI data (CC BY-NC-SA 3.0): they are
read in place and never copied into this repository. ``example_0`` is monocular (arbitrary scale, meaningful
only with a scale alignment); ``example_1`` is metric.
"""

from __future__ import annotations

import sys
from pathlib import Path

from api_schemas.reports import ALIGNMENT_MODES
from model.evaluation import evaluate
from model.trajectory import read_kitti

DEFAULT_REFERENCE = Path("/work/shared/reference/kitti_odometry")
EXAMPLES = ("example_0", "example_1")
SEQUENCES = ("09", "10")


def main(argv: list[str]) -> int:
    root = Path(argv[1]) if len(argv) > 1 else DEFAULT_REFERENCE
    if not (root / "poses").is_dir():
        print(f"error: {root}/poses not found", file=sys.stderr)
        return 2
    header = f"{'prediction':<10} {'seq':<3} {'align':<10} {'t_err %':>8} {'r_err deg/100m':>14} {'ATE m':>9} " \
             f"{'RPE m':>7} {'RPE deg':>7} {'scale':>8} {'segments':>8}"
    print(header)
    print("-" * len(header))
    for example in EXAMPLES:
        for seq in SEQUENCES:
            gt = read_kitti(root / "poses" / f"{seq}.txt")
            pred = read_kitti(root / "published_predictions" / example / f"{seq}.txt")
            for mode in ALIGNMENT_MODES:
                r = evaluate(gt, pred, mode)
                print(f"{example:<10} {seq:<3} {mode:<10} {r.t_err_pct:>8.3f} {r.r_err_deg_per_100m:>14.3f} "
                      f"{r.ate_rmse_m:>9.3f} {r.rpe_trans_m:>7.4f} {r.rpe_rot_deg:>7.4f} {r.scale:>8.4f} "
                      f"{r.n_segments:>8d}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
