"""scripts/stereo_objective_probe.py: the stereo objective between a disparity and the truth, as docs/accuracy.md reads it."""

import pytest
import torch
import torch.nn.functional as F

from model.training.config import preset
from tests.script_module import load_script


@pytest.fixture(scope="module")
def script():
    return load_script("stereo_objective_probe")


def _stereo_pair(disparity_px: int, h: int = 48, w: int = 128) -> tuple[torch.Tensor, torch.Tensor]:
    """A textured left image and the right image of a fronto-parallel scene ``disparity_px`` pixels away."""
    torch.manual_seed(0)
    left = F.avg_pool2d(torch.rand(1, 3, h + 2, w + 2), 3, stride=1)
    right = torch.roll(left, shifts=-disparity_px, dims=-1)  # right(x) = left(x + d)
    return left, right


def test_the_true_disparity_is_the_objectives_minimum_on_the_path(script):
    left, right = _stereo_pair(4)
    w = left.shape[-1]
    true_disp = torch.full((1, 2, *left.shape[-2:]), 4.0 / w)
    off_by_a_pixel = true_disp + 1.0 / w
    path = script.objective_along_path(off_by_a_pixel, true_disp, left, right, preset("cpu").loss)
    totals = {lam: terms["total"] for lam, terms in path.items()}
    assert min(totals, key=totals.get) == 1.0
    assert totals[0.0] > 1.5 * totals[1.0]
    assert path[1.0]["stereo"] < path[0.0]["stereo"]


def test_pixels_without_a_true_disparity_keep_the_estimate(script):
    left, right = _stereo_pair(4)
    disp = torch.full((1, 2, *left.shape[-2:]), 5.0 / left.shape[-1])
    path = script.objective_along_path(disp, torch.zeros_like(disp), left, right, preset("cpu").loss)
    assert len({round(terms["total"], 9) for terms in path.values()}) == 1
