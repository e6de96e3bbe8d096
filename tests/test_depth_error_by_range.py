"""scripts/depth_error_by_range.py: the disparity error by true depth that docs/accuracy.md reads DepthNet's bias from."""

import numpy as np
import pytest

from tests.script_module import load_script


@pytest.fixture(scope="module")
def script():
    return load_script("depth_error_by_range")


def test_a_bias_in_one_range_is_read_in_that_range_only(script):
    fx_baseline = 100.0
    depth_m = np.geomspace(2.0, 200.0, 4000).reshape(40, 100)
    true_disp = fx_baseline / depth_m
    true_disp[0, :10] = 0.0  # sky: no true depth
    disp = true_disp.copy()
    far = (depth_m >= 20.0) & (depth_m < 40.0)
    disp[far] += 0.3
    rows = script.disparity_error_by_range(disp, true_disp, fx_baseline)
    assert list(rows) == ["0-5 m", "5-10 m", "10-20 m", "20-40 m", "40-80 m", ">80 m"]
    assert sum(row["share"] for row in rows.values()) == pytest.approx(1.0)
    assert rows["20-40 m"]["error_px"] == pytest.approx(0.3)
    assert rows["20-40 m"]["ratio"] > 1.05
    for label in ("0-5 m", "5-10 m", "10-20 m", "40-80 m", ">80 m"):
        assert rows[label]["ratio"] == pytest.approx(1.0) and rows[label]["error_px"] == pytest.approx(0.0)


def test_shapes_must_agree(script):
    with pytest.raises(ValueError, match="shapes differ"):
        script.disparity_error_by_range(np.ones((2, 3)), np.ones((3, 2)), 100.0)
