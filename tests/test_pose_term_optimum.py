"""scripts/pose_term_optimum.py: the pose search that docs/accuracy.md reads each training term's pose bias from."""

import math

import pytest
import torch

from model.geometry_torch import pose_vector_to_matrix
from model.warping import rigid_flow
from tests.script_module import load_script

YAW_RAD = math.radians(0.05)


@pytest.fixture(scope="module")
def script():
    return load_script("pose_term_optimum")


def _scene() -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Two pairs of a 24x80 view: depth ``(2,1,24,80)`` m (a slope from 4 to 40 m, so that a turn and a
    sideways step move the pixels differently), ``K (3,3)`` and a 1 m forward step ``T_source_target (2,4,4)``."""
    columns = torch.linspace(4.0, 40.0, 80).expand(24, 80)
    rows = torch.linspace(0.8, 1.2, 24)[:, None]
    depth = (columns * rows).expand(2, 1, 24, 80).contiguous()
    K = torch.tensor([[60.0, 0.0, 39.5], [0.0, 60.0, 11.5], [0.0, 0.0, 1.0]])
    T = torch.eye(4).repeat(2, 1, 1)
    T[:, 2, 3] = 1.0
    return depth, K, T


def test_the_rigid_flow_search_finds_the_turn_that_the_measured_flow_holds(script):
    depth, K, T = _scene()
    turned = T @ pose_vector_to_matrix(torch.tensor([[0.0, YAW_RAD, 0.0, 0.0, 0.0, 0.0]] * 2))
    measured, _ = rigid_flow(depth, torch.linalg.inv(turned), K.expand(2, 3, 3))
    offset = script.rigid_flow_optimum(depth, measured, T, K, norm_px=10.0)
    assert offset.shape == (2, 6)
    assert offset[:, 1] == pytest.approx([YAW_RAD] * 2, rel=0.02)
    others = offset[:, [0, 2, 3, 4, 5]]
    assert others.abs().max() < 0.02 * YAW_RAD  # no other pose element takes the turn


def test_the_rigid_flow_search_stays_at_the_true_step_when_the_flow_is_its_own(script):
    depth, K, T = _scene()
    measured, _ = rigid_flow(depth, torch.linalg.inv(T), K.expand(2, 3, 3))
    offset = script.rigid_flow_optimum(depth, measured, T, K, norm_px=10.0)
    assert offset.abs().max() < 1e-6
