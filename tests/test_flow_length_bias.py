"""scripts/flow_length_bias.py: the length-ratio reading behind the flow table of docs/accuracy.md."""

import cv2
import numpy as np
import pytest

from tests.script_module import load_script


@pytest.fixture(scope="module")
def script():
    return load_script("flow_length_bias")


def test_length_ratios_read_each_bin_of_a_flow_that_is_half_as_long_above_20_px(script):
    h, w = 64, 80
    v, u = np.mgrid[0:h, 0:w].astype(np.float32)
    length = u * 60.0 / (w - 1)  # 0..60 px across the image
    angle = v / h * np.pi
    truth = np.stack([length * np.cos(angle), length * np.sin(angle)], axis=2)
    estimate = np.where((length > 20.0)[..., None], 0.5 * truth, truth)
    estimate[..., 0] += 0.3 * np.sin(angle) * (length > 0)  # a perpendicular error does not change the reading
    estimate[..., 1] -= 0.3 * np.cos(angle) * (length > 0)
    ratios = script.length_ratios(estimate, truth, np.ones((h, w), bool))
    np.testing.assert_allclose(ratios, [1.0, 1.0, 1.0, 0.5, 0.5], atol=1e-4)
    ratios = script.length_ratios(estimate, truth, length < 10.0)  # too few valid pixels above 10 px: NaN
    assert np.isnan(ratios[2:]).all() and np.allclose(ratios[:2], 1.0)


def test_shrink_flow_converts_pixels_to_the_new_size(script):
    flow = np.zeros((40, 60, 2), np.float32)
    flow[..., 0], flow[..., 1] = 6.0, -4.0
    small = script.shrink_flow(flow, 30, 10, cv2.INTER_AREA)
    assert small.shape == (10, 30, 2)
    np.testing.assert_allclose(small[..., 0], 3.0)
    np.testing.assert_allclose(small[..., 1], -1.0)
