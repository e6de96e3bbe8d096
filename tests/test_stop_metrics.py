"""Stop metrics: ground-truth stops, drift during them, and the error on moving frames."""

from __future__ import annotations

import numpy as np
import pytest

from model.stop_metrics import ground_truth_stops, moving_step_error, stop_drift_m
from model.trajectory import Trajectory


def _straight(steps_m: list[float]) -> Trajectory:
    """A drive along +z with the given per-frame step lengths (metres)."""
    z = np.concatenate([[0.0], np.cumsum(steps_m)])
    T = np.tile(np.eye(4), (len(z), 1, 1))
    T[:, 2, 3] = z
    return Trajectory(T, np.arange(len(z)) / 10.0, np.arange(len(z)))


def test_stops_are_the_runs_of_still_frames_long_enough():
    gt = _straight([1.0] * 3 + [0.0] * 6 + [1.0] * 2 + [0.0] * 2 + [1.0])
    # frames 3..9 stand still (6 still pairs); the 2-pair pause later is shorter than min_frames=5
    assert ground_truth_stops(gt.T_world_cam, min_frames=5) == [(3, 9)]
    assert ground_truth_stops(gt.T_world_cam, min_frames=3) == [(3, 9), (11, 13)]


def test_a_stop_at_the_end_is_found():
    gt = _straight([1.0, 1.0] + [0.0] * 5)
    assert ground_truth_stops(gt.T_world_cam, min_frames=5) == [(2, 7)]


def test_drift_is_what_the_estimate_moved_during_the_stop():
    gt = _straight([1.0] * 3 + [0.0] * 6 + [1.0] * 3)
    creeping = _straight([1.0] * 3 + [0.01] * 6 + [1.0] * 3)
    assert stop_drift_m(gt, creeping) == [pytest.approx(0.06)]
    assert stop_drift_m(gt, gt) == [0.0]


def test_moving_error_ignores_the_still_pairs():
    gt = _straight([1.0] * 4 + [0.0] * 6)
    pred = _straight([1.1] * 4 + [0.5] * 6)  # 10 cm off on each moving pair; the still pairs do not count
    result = moving_step_error(gt, pred)
    assert result["pairs"] == 4
    assert result["mean_m"] == pytest.approx(0.1)
    assert result["relative_pct"] == pytest.approx(10.0)


def test_fewer_than_two_common_frames_is_an_error():
    gt = _straight([1.0, 1.0])
    lone = Trajectory(np.eye(4)[None], np.array([0.0]), np.array([0]))
    with pytest.raises(ValueError, match="fewer than 2"):
        stop_drift_m(gt, lone)
