"""scripts/pose_hint_error.py: the reading of the pose hints against the truth behind the figures of docs/accuracy.md."""

import numpy as np
import pytest

from model.geometry import axis_angle_to_matrix, make_transform
from tests.script_module import load_script


@pytest.fixture(scope="module")
def script():
    return load_script("pose_hint_error")


def test_hint_errors_read_a_turned_short_hint_and_skip_unhinted_and_still_pairs(script):
    forward = make_transform(np.eye(3), np.array([0.0, 0.0, 1.0]))
    truth = np.stack([forward, forward, forward, np.eye(4)])
    yawed = make_transform(axis_angle_to_matrix(np.array([0.0, np.radians(0.01), 0.0])), np.array([0.0, 0.0, 0.98]))
    hints = np.stack([yawed, yawed, np.full((4, 4), np.nan), np.eye(4)])
    errors = script.hint_errors(hints, truth)
    assert (errors["pairs"], errors["unhinted"]) == (2, 1)
    assert errors["translation_error_m"] == pytest.approx(0.02, abs=1e-4)
    assert errors["rotation_error_deg"] == pytest.approx(0.01, abs=1e-4)
    np.testing.assert_allclose(errors["bias_deg_per_frame"], [0.0, 0.01, 0.0], atol=1e-4)
    assert errors["length_ratio"] == pytest.approx(0.98, abs=1e-4)
