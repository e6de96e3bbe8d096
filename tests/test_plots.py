"""model.plots: PNG files are written, decode as images and carry real content."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from api_schemas.reports import EvaluationReport
from model.evaluation import aligned_in_ground_truth_frame, evaluate
from model.plots import plot_errors_vs_length, plot_errors_vs_speed, plot_top_view
from model.trajectory import Trajectory
from tests.trajectory_factory import drive, similarity_applied


def _decoded(path: Path) -> np.ndarray:
    assert path.is_file() and path.stat().st_size > 10_000, path
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    assert image is not None and image.shape[0] > 300 and image.shape[1] > 300
    assert image.std() > 10  # not a blank canvas
    return image


def _estimates(gt: Trajectory) -> dict[str, Trajectory]:
    steps = gt.relative_motions()
    bent = steps.copy()
    bent[:, :3, 3] *= 1.03
    return {"scaled": Trajectory.from_relative(bent, gt.timestamps_s, gt.frame_indices),
            "shifted": similarity_applied(gt, np.eye(3), np.array([3.0, 0.0, 0.0]), 1.0)}


def test_top_view_png(tmp_path: Path):
    gt = drive(900, step_m=1.1, seed=2)
    estimates = {name: aligned_in_ground_truth_frame(gt, traj) for name, traj in _estimates(gt).items()}
    written = plot_top_view(tmp_path / "sub" / "top.png", gt, estimates)
    assert written == tmp_path / "sub" / "top.png"
    image = _decoded(written)
    colours = image.reshape(-1, 3)
    assert len(np.unique(colours // 32, axis=0)) > 4  # several line colours, not just black on white
    _decoded(plot_top_view(tmp_path / "nogt.png", None, estimates))


def test_error_curves_png(tmp_path: Path):
    gt = drive(1200, step_m=1.1, seed=4)
    reports = {name: evaluate(gt, traj) for name, traj in _estimates(gt).items()}
    assert all(r.per_length and r.per_speed for r in reports.values())
    length_png = _decoded(plot_errors_vs_length(tmp_path / "len.png", reports))
    speed_png = _decoded(plot_errors_vs_speed(tmp_path / "speed.png", reports))
    assert length_png.shape[1] > length_png.shape[0]  # two panels side by side
    assert speed_png.shape[1] > speed_png.shape[0]


def test_error_curves_without_segments_still_render(tmp_path: Path):
    gt = drive(50, seed=1)
    report = evaluate(gt, gt)
    assert report.t_err_pct is None
    _decoded(plot_errors_vs_length(tmp_path / "empty.png", {"short": report}))
    empty: dict[str, EvaluationReport] = {}
    _decoded(plot_errors_vs_speed(tmp_path / "none.png", empty))
