"""Pose hints: the classical stereo VO's steps of a rendered drive, the frame stores and windows that carry them
(mirrored windows included), and the training term that pulls F2FPE towards them (``LossConfig.pose_hints``)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from model.geometry import make_transform, matrix_to_pose_vector, rotation_angle, se3_inverse
from model.geometry_torch import pose_vector_to_matrix
from model.mirror import mirrored_motion_from_left
from model.sequence import StereoFrame, StereoSequence
from model.training.config import DataConfig, LossConfig, TrainConfig
from model.training.data import FrameStore, WindowSampler
from model.training.objective import pose_hint_term
from model.training.pose_hints import sequence_pose_hints
from model.training.trainer import LOG_NAME
from services.cli import build_app
from tests.stereo_scene import street_sequence


@pytest.fixture(scope="module")
def street():
    """16 rendered frames at 1 m per frame, half KITTI size (the classical estimator's own test drive)."""
    return street_sequence(16, 620, 188, speed_m=1.0, seed=4)


def _step_errors(T_est: np.ndarray, T_true: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-step translation error (m) and rotation error (deg) of ``(N,4,4)`` steps."""
    E = se3_inverse(T_true) @ T_est
    return np.linalg.norm(E[:, :3, 3], axis=1), np.degrees([rotation_angle(e[:3, :3]) for e in E])


def test_pose_hints_measure_the_drives_steps(street):
    indices = np.arange(street.length)
    hints = sequence_pose_hints(street, indices)
    truth = street.ground_truth.select(indices).relative_motions()
    assert hints.shape == (street.length - 1, 4, 4) and np.isfinite(hints).all()
    t_err, r_err = _step_errors(hints, truth)
    assert t_err.mean() < 0.02 and r_err.mean() < 0.05, (t_err.mean(), r_err.mean())
    # every second stored frame: the hints span the skipped frame
    every_other = sequence_pose_hints(street, indices[::2])
    t_err, _ = _step_errors(every_other, street.ground_truth.select(indices[::2]).relative_motions())
    assert every_other.shape == (len(indices[::2]) - 1, 4, 4) and t_err.mean() < 0.03


def test_pairs_with_an_unmeasured_frame_get_no_hint(street):
    """A blank frame gets the motion prior: both pairs that touch it have no hint, the rest keep theirs."""
    frames = list(street)
    blank = np.zeros_like(frames[6].left)
    frames[6] = StereoFrame(frames[6].index, frames[6].timestamp_s, blank, blank.copy())
    damaged = StereoSequence(street.calibration, lambda: iter(frames), len(frames), street.ground_truth, "blank")
    hints = sequence_pose_hints(damaged, np.arange(len(frames)))
    unhinted = [k for k in range(len(hints)) if np.isnan(hints[k]).any()]
    assert unhinted == [5, 6]
    t_err, _ = _step_errors(np.delete(hints, unhinted, axis=0),
                            np.delete(street.ground_truth.relative_motions(), unhinted, axis=0))
    assert t_err.mean() < 0.02


def test_frame_stores_cache_pose_hints_and_mirrored_windows_mirror_them(street, tmp_path):
    store = FrameStore.from_sequence(street, 64, 192, cache_dir=tmp_path, with_pose_hints=True)
    assert store.pose_hints.shape == (street.length - 1, 4, 4)
    (cached,) = tmp_path.glob("*-posehints-v*.npy")
    again = FrameStore.from_sequence(street, 64, 192, cache_dir=tmp_path, with_pose_hints=True)
    assert isinstance(again.pose_hints, np.memmap)  # read back, not estimated again
    np.testing.assert_array_equal(np.asarray(again.pose_hints), store.pose_hints)
    assert FrameStore.from_sequence(street, 64, 192).pose_hints is None

    plain = WindowSampler([store], DataConfig(window=3, augment_prob=0.0), seed=3).sample(4)
    mirrored = WindowSampler([store], DataConfig(window=3, augment_prob=0.0, mirror_prob=1.0), seed=3).sample(4)
    assert plain.pose_hints.shape == (4, 2, 4, 4)
    baseline = street.calibration.baseline_m
    expected = mirrored_motion_from_left(plain.pose_hints.double().numpy(), baseline)
    np.testing.assert_allclose(mirrored.pose_hints.double().numpy(), expected, atol=1e-6)
    # a mirrored world turns the other way: the mirrored hints' yaw flips sign
    yaw = matrix_to_pose_vector(plain.pose_hints[0, 0].double().numpy())[1]
    assert matrix_to_pose_vector(expected[0, 0])[1] == pytest.approx(-yaw, abs=1e-9)


def test_the_pose_hint_term_pulls_towards_the_hint_and_skips_unhinted_pairs():
    hint = torch.from_numpy(np.stack([make_transform(np.eye(3), np.array([0.0, 0.0, 1.0])),
                                      np.full((4, 4), np.nan)])).float()
    at_hint = torch.tensor([[0.0, 0.0, 0.0, 0.0, 0.0, 1.0], [0.3, 0.3, 0.3, 5.0, 5.0, 5.0]])
    assert float(pose_hint_term(at_hint, hint, 10.0)) == pytest.approx(0.0, abs=1e-6)
    short = torch.tensor([[0.0, 0.0, 0.0, 0.0, 0.0, 0.9], [0.0] * 6], requires_grad=True)
    term = pose_hint_term(short, hint, 10.0)
    assert float(term.detach()) == pytest.approx(0.1, abs=1e-5)
    (grad,) = torch.autograd.grad(term, short)
    assert grad[0, 5] < 0 and torch.all(grad[1] == 0)  # descending lengthens the step; no pull without a hint
    turned = torch.tensor([[0.0, 0.002, 0.0, 0.0, 0.0, 1.0]])
    assert float(pose_hint_term(turned, hint[:1], 10.0)) == pytest.approx(0.02, rel=1e-3)
    assert float(pose_hint_term(turned, hint[1:], 10.0)) == 0.0


def test_the_pose_hints_match_the_networks_pose_vectors():
    """The term's rotation error is the pose vector's own angle for a small turn about one axis."""
    T = pose_vector_to_matrix(torch.tensor([[0.0, 0.0, 0.004, 0.1, 0.0, 1.0]], dtype=torch.float64))
    assert float(pose_hint_term(torch.tensor([[0.0, 0.0, 0.0, 0.1, 0.0, 1.0]]), T.float(), 1.0)) \
        == pytest.approx(0.004, rel=1e-3)


def test_train_cli_trains_with_pose_hints(street, tmp_path):
    from model.data.folder import write_folder_sequence

    data = write_folder_sequence(street, tmp_path / "street")
    out = tmp_path / "run"
    result = CliRunner().invoke(build_app(), [
        "train", "--config", "cpu", "--data", str(data), "--steps", "2", "--out", str(out), "--size", "64x192",
        "--no-tape", "--l-pose-hints", "0.5", "--pose-hint-rotation-weight", "30", "--cache", str(tmp_path / "cache"), "-q"])
    assert result.exit_code == 0, result.output
    config = TrainConfig.from_json((out / "config.json").read_text())
    assert (config.loss.pose_hints, config.loss.pose_hint_rotation_m_per_rad) == (0.5, 30.0)
    assert LossConfig().pose_hints == 0.0
    rows = [json.loads(line) for line in (out / LOG_NAME).read_text().splitlines()]
    full = [row for row in rows if row["stage"] == "full"]
    assert full and all(np.isfinite(row["pose_hint"]) and row["pose_hint"] > 0 for row in full)
    assert list((tmp_path / "cache").glob("*-posehints-v*.npy"))


def test_train_cli_refuses_a_rotation_weight_that_is_not_positive(tmp_path):
    result = CliRunner().invoke(build_app(), ["train", "--config", "cpu", "--data", "synthetic:kitti-like:frames=4",
                                              "--out", str(tmp_path / "run"), "--pose-hint-rotation-weight", "0",
                                              "-q"])
    assert result.exit_code == 2
    assert "pose_hint_rotation_m_per_rad" in result.output, result.output
