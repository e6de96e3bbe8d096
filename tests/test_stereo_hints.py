"""Stereo hints: SGBM's disparity of rendered pairs, its mirror symmetry, the frame stores and windows that carry
it, and the training term that pulls DepthNet towards it (``LossConfig.stereo_hints``)."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from model.synthetic import make_scenario
from model.training.config import DataConfig, LossConfig, TrainConfig
from model.training.data import FrameStore, WindowSampler
from model.training.objective import STEREO_HINT_MIN_PX, stereo_terms
from model.training.stereo_hints import stereo_hints
from services.cli import build_app
from tests import plane_scene as ps
from tests.test_training import train_depth_only_on_the_plane


@pytest.fixture(scope="module")
def rendered_pair():
    """A kitti-like pair at 192x640, its rig's ``fx * baseline`` at 96x320 (px m) and the true depths."""
    scenario = make_scenario("kitti-like", 40, seed=7, size=(192, 640))
    frame = scenario.render(20, with_flow=False)
    fx_baseline = scenario.calibration.scaled_to(320, 96).fx * scenario.calibration.baseline_m
    return frame, fx_baseline


def _true_disparity_px(depth_m: np.ndarray, fx_baseline: float) -> np.ndarray:
    inverse = np.where(np.isfinite(depth_m) & (depth_m > 0), 1.0 / np.maximum(depth_m, 1e-6), 0.0)
    return fx_baseline * cv2.resize(inverse.astype(np.float32), (320, 96), interpolation=cv2.INTER_AREA)


def test_hints_read_the_renderers_disparity_in_both_views(rendered_pair):
    frame, fx_baseline = rendered_pair
    hints = stereo_hints(frame.left, frame.right, 320, 96)
    assert hints.shape == (2, 96, 320) and hints.dtype == np.float32
    for view, depth in enumerate((frame.depth_m, frame.right_depth_m)):
        hint_px = hints[view] * 320
        truth_px = _true_disparity_px(depth, fx_baseline)
        known = np.isfinite(hint_px) & (truth_px >= STEREO_HINT_MIN_PX)
        assert known.mean() > 0.5
        ratio = hint_px[known] / truth_px[known]
        assert abs(np.median(ratio) - 1.0) < 0.02
        assert np.median(np.abs(hint_px[known] - truth_px[known])) < 0.2
    assert np.isnan(hints).any()  # the matcher leaves pixels it cannot match without a hint


def test_the_mirrored_pair_has_the_mirrored_hints(rendered_pair):
    """What the sampler does to a mirrored window's hints is what matching the mirrored pair gives."""
    frame, _ = rendered_pair
    hints = stereo_hints(frame.left, frame.right, 320, 96)
    mirrored = stereo_hints(np.ascontiguousarray(frame.right[:, ::-1]), np.ascontiguousarray(frame.left[:, ::-1]),
                            320, 96)
    np.testing.assert_array_equal(mirrored, hints[::-1, :, ::-1])


def test_frame_stores_match_and_cache_hints_and_windows_carry_them(tmp_path):
    seq = ps.sequence(frames=5, width=200, height=80)
    store = FrameStore.from_sequence(seq, 64, 160, cache_dir=tmp_path, with_hints=True)
    assert store.hints.shape == (5, 2, 64, 160) and store.hints.dtype == np.float16
    assert np.isfinite(store.hints).mean() > 0.3
    (cached,) = tmp_path.glob("*-hints-v*.npy")
    again = FrameStore.from_sequence(seq, 64, 160, cache_dir=tmp_path, with_hints=True)
    assert isinstance(again.hints, np.memmap)  # read back from the cache, not matched again
    np.testing.assert_array_equal(np.asarray(again.hints), store.hints)
    assert FrameStore.from_sequence(seq, 64, 160).hints is None

    plain = WindowSampler([store], DataConfig(window=3, augment_prob=0.0), seed=3).sample(4)
    mirrored = WindowSampler([store], DataConfig(window=3, augment_prob=0.0, mirror_prob=1.0), seed=3).sample(4)
    assert plain.hints.shape == (4, 3, 2, 64, 160)
    torch.testing.assert_close(mirrored.hints, plain.hints.flip(2).flip(-1), equal_nan=True)
    torch.testing.assert_close(mirrored.left, plain.right.flip(-1))


def _shifted_pair(shift_px: int) -> tuple[torch.Tensor, torch.Tensor]:
    """A random texture as the right image and the same texture ``shift_px`` to the right as the left one:
    a plane at ``shift_px`` of disparity, ``(1,3,32,96)`` each."""
    generator = torch.Generator().manual_seed(0)
    texture = torch.nn.functional.interpolate(torch.rand(1, 3, 16, 64, generator=generator), size=(32, 128),
                                              mode="bilinear", align_corners=False)
    right = texture[..., 16:112]
    left = texture[..., 16 - shift_px:112 - shift_px]
    return left.contiguous(), right.contiguous()


def _hint_term(disp_px: float, hint_px: float, left, right) -> tuple[float, float]:
    """The stereo-hint term and its derivative by DepthNet's (constant) disparity, at both views."""
    width = left.shape[-1]
    disp = torch.full((1, 2, 32, width), disp_px / width, requires_grad=True)
    hints = torch.full((1, 2, 32, width), hint_px / width)
    term = stereo_terms([disp], [left], [right], LossConfig(stereo_hints=1.0), hints)["stereo_hint"]
    (grad,) = torch.autograd.grad(term, disp)
    return float(term.detach()), float(grad.sum())


def test_the_hint_term_pulls_depth_net_only_where_the_hint_synthesises_better():
    left, right = _shifted_pair(4)
    term, grad = _hint_term(2.8, 4.0, left, right)  # DepthNet 30 % short, the hint right
    assert term == pytest.approx(np.log(4.0 / 2.8), rel=0.05)
    assert grad < 0  # descending raises the disparity towards the hint
    # a hint worse than DepthNet's own disparity pulls at a few border pixels at most, one under 1 px never
    assert _hint_term(4.0, 2.8, left, right)[0] < 0.01 * np.log(4.0 / 2.8)
    assert _hint_term(4.0, 0.5, left, right)[0] == 0.0
    with pytest.raises(ValueError, match="no stereo hints"):
        stereo_terms([torch.full((1, 2, 32, 96), 0.04)], [left], [right], LossConfig(stereo_hints=1.0))
    assert "stereo_hint" not in stereo_terms([torch.full((1, 2, 32, 96), 0.04)], [left], [right], LossConfig())


def test_train_cli_trains_with_stereo_hints(tmp_path):
    out = train_depth_only_on_the_plane(tmp_path, "--l-hints", "0.5", "--pose-depth-hints", "--pose-hinted-only",
                                        "--mirror-keeps-cx", "--shift-px", "3")
    config = TrainConfig.from_json((out / "config.json").read_text())
    loss = config.loss
    assert (loss.stereo_hints, loss.pose_depth_from_hints, loss.pose_hinted_pixels_only) == (0.5, True, True)
    assert (config.data.mirror_keeps_cx, config.data.shift_px) == (True, 3)
    rows = [json.loads(line) for line in (out / "train_log.jsonl").read_text().splitlines()]
    assert all(np.isfinite(row["stereo_hint"]) and row["stereo_hint"] > 0 for row in rows)


def test_train_cli_refuses_hinted_pixels_only_without_the_hints_depth(tmp_path):
    result = CliRunner().invoke(build_app(), ["train", "--config", "cpu", "--data", "synthetic:kitti-like:frames=4",
                                              "--out", str(tmp_path / "run"), "--pose-hinted-only", "-q"])
    assert result.exit_code == 2
    assert "pose_hinted_pixels_only needs loss.pose_depth_from_hints" in result.output
