"""scripts/pose_error_breakdown.py: the per-axis bias, roll-per-metre and step-length readings of docs/accuracy.md."""

import numpy as np
import pytest

from model.geometry import euler_to_matrix, matrix_to_euler
from model.trajectory import Trajectory
from tests.script_module import load_script


@pytest.fixture(scope="module")
def script():
    return load_script("pose_error_breakdown")


def _drive(step_m: np.ndarray, euler_rad: np.ndarray) -> Trajectory:
    """A trajectory of forward steps ``step_m (N,)`` m with per-step rotations ``euler_rad (N,3)``."""
    steps = np.tile(np.eye(4), (len(step_m), 1, 1))
    steps[:, :3, :3] = euler_to_matrix(euler_rad)
    steps[:, 2, 3] = step_m
    n = len(step_m) + 1
    return Trajectory.from_relative(steps, np.arange(n) * 0.1, np.arange(n))


def test_a_roll_that_grows_with_speed_and_steps_short_at_speed_are_read_as_such(script):
    rng = np.random.default_rng(0)
    step_m = rng.uniform(0.2, 1.4, 600)
    euler_true = np.zeros((600, 3))
    euler_true[:, 1] = np.radians(0.3) * np.sin(np.arange(600) / 40.0)  # turns both ways
    roll_per_m = np.radians(-0.014)
    euler_est = euler_true.copy()
    euler_est[:, 2] += roll_per_m * step_m
    short_at_speed = np.where(step_m > 1.0, 0.9, 1.0)
    gt, estimate = _drive(step_m, euler_true), _drive(step_m * short_at_speed, euler_est)
    row = script.breakdown(gt, estimate)
    intercept, slope = row["roll_per_m_deg"]
    assert abs(intercept) < 1e-4 and slope == pytest.approx(-0.014, abs=1e-4)
    assert row["bias_deg_per_frame"][0] == pytest.approx(0.0, abs=1e-6)  # no pitch error put in
    assert row["length_ratio_by_step"]["0.05-0.5 m"] == pytest.approx(1.0)
    assert row["length_ratio_by_step"]["1-1.5 m"] == pytest.approx(0.9)
    # the oracles remove what they replace: the true roll leaves the step error, the true lengths the roll
    assert row["true_roll"][1] < 0.1 * row["t_err_r_err"][1]
    assert row["true_lengths"][0] < row["t_err_r_err"][0]
    assert row["true_rotations"][1] == pytest.approx(0.0, abs=1e-6)


def test_smoothing_the_step_errors_keeps_a_shared_error_and_removes_one_that_alternates(script):
    rng = np.random.default_rng(1)
    step_m = rng.uniform(0.5, 1.4, 400)
    euler_true = np.zeros((400, 3))
    euler_true[:, 1] = np.radians(0.3) * np.sin(np.arange(400) / 30.0)
    gt = _drive(step_m, euler_true)
    steps_true = gt.relative_motions()
    # a yaw bias that every step shares, and a step-length error that flips sign from step to step
    euler_est = euler_true.copy()
    euler_est[:, 1] += np.radians(0.02)
    alternating = 1.0 + 0.05 * (-1.0) ** np.arange(400)
    estimate = _drive(step_m * alternating, euler_est)
    steps_est = estimate.relative_motions()
    np.testing.assert_allclose(script.smoothed_errors(steps_true, steps_est, 1), steps_est, atol=1e-12)
    smoothed = script.smoothed_errors(steps_true, steps_est, 3)
    interior = slice(1, -1)
    np.testing.assert_allclose(matrix_to_euler(smoothed[interior, :3, :3])[:, 1] - euler_true[interior, 1],
                               np.radians(0.02), atol=1e-9)  # the shared bias stays

    def length_error(steps: np.ndarray) -> float:
        return float(np.abs(np.linalg.norm(steps[interior, :3, 3], axis=1) / step_m[interior] - 1.0).mean())

    assert length_error(steps_est) == pytest.approx(0.05)
    assert length_error(smoothed) < 0.5 * 0.05  # the alternating error mostly goes, more so over more steps
    assert length_error(script.smoothed_errors(steps_true, steps_est, 9)) < 0.2 * 0.05
    drive = script.smoothed_errors(steps_true, steps_est, None)
    np.testing.assert_allclose(matrix_to_euler(drive[:, :3, :3])[:, 1] - euler_true[:, 1], np.radians(0.02),
                               atol=1e-9)
    row = script.breakdown(gt, estimate)
    assert set(row["smoothed_steps"]) == {"3", "5", "9", "33", "drive"}
    with pytest.raises(ValueError, match="odd"):
        script.smoothed_errors(steps_true, steps_est, 4)
