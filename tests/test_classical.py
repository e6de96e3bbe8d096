"""The classical stereo VO on rendered street sequences (real images, real OpenCV, no mocks)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from model.classical import (FALLBACK_MOTION_PRIOR, FALLBACK_STATIONARY, FLAG_DUPLICATE, FLAG_RIGHT_EQUALS_LEFT,
                             FLAG_UNIFORM, ClassicalConfig, ClassicalStereoVO, ClassicalTracker, scale_motion)
from model.errors import CancelledError
from model.estimator import Estimator
from model.geometry import axis_angle_to_matrix, make_transform, rotation_angle, se3_inverse
from model.sequence import StereoFrame, StereoSequence
from model.synthetic import make_sequence
from model.trajectory import Trajectory
from tests.stereo_scene import street_sequence

DIAGNOSTIC_KEYS = {"index", "n_features", "n_tracked", "n_inliers", "reprojection_error_px", "fallback",
                   "stationary", "flags", "time_ms"}


def _frames_sequence(template: StereoSequence, frames: list[StereoFrame], name: str = "") -> StereoSequence:
    """A sequence over an in-memory list of frames, with the template's calibration and ground truth."""
    return StereoSequence(template.calibration, lambda: iter(frames), len(frames), template.ground_truth, name)


def _end_errors(seq: StereoSequence, traj: Trajectory) -> tuple[float, float, float]:
    """(translation error %, rotation error deg/100 m, path m) of the last pose, no alignment."""
    gt = seq.ground_truth.select(traj.frame_indices).relative_to_first()
    E = se3_inverse(gt.T_world_cam[-1]) @ traj.T_world_cam[-1]
    length = gt.path_length_m()
    return (100 * np.linalg.norm(E[:3, 3]) / length, 100 * np.degrees(rotation_angle(E[:3, :3])) / length, length)


@pytest.fixture(scope="module")
def moving() -> tuple[StereoSequence, list[StereoFrame]]:
    """45 frames at 1 m per frame, half KITTI size, sensor noise 1 grey level."""
    seq = street_sequence(45, 620, 188, speed_m=1.0, seed=4)
    return seq, list(seq)


@pytest.fixture(scope="module")
def moving_result(moving) -> tuple:
    seq, frames = moving
    calls = []
    result = ClassicalStereoVO().estimate(_frames_sequence(seq, frames), progress=lambda d, t: calls.append((d, t)))
    return result, calls


def test_is_an_estimator():
    import inspect

    vo = ClassicalStereoVO()
    assert vo.name == "classical"
    ours = inspect.signature(vo.estimate).parameters
    protocol = inspect.signature(Estimator.estimate).parameters
    assert list(ours) == [p for p in protocol if p != "self"]


def test_accuracy_on_short_street(moving, moving_result):
    seq, _ = moving
    result, _ = moving_result
    t_err, r_err, length = _end_errors(seq, result.trajectory)
    assert length > 40
    assert t_err < 1.5, t_err
    assert r_err < 1.0, r_err
    assert all(f["fallback"] is None for f in result.frames[1:])
    gt = seq.ground_truth
    pos_err = np.linalg.norm(result.trajectory.positions - gt.positions, axis=1)
    assert pos_err.max() < 0.02 * length


def test_trajectory_layout_and_diagnostics(moving, moving_result):
    seq, frames = moving
    result, calls = moving_result
    traj = result.trajectory
    assert len(traj) == len(frames) == len(result.frames)
    np.testing.assert_allclose(traj.T_world_cam[0], np.eye(4), atol=1e-12)
    np.testing.assert_array_equal(traj.frame_indices, [f.index for f in frames])
    np.testing.assert_allclose(traj.timestamps_s, [f.timestamp_s for f in frames])
    for i, diag in enumerate(result.frames):
        assert DIAGNOSTIC_KEYS <= set(diag), set(diag) ^ DIAGNOSTIC_KEYS
        assert diag["index"] == frames[i].index
        assert isinstance(diag["flags"], list)
        assert diag["time_ms"] > 0
    moving_diags = result.frames[1:]
    assert min(d["n_inliers"] for d in moving_diags) >= 100
    assert min(d["n_features"] for d in result.frames) >= 200
    assert all(0 < d["reprojection_error_px"] < 1.0 for d in moving_diags)
    json.dumps(result.frames)
    json.dumps(result.info)
    assert result.info["estimator"] == "classical" and result.info["n_frames"] == len(frames)
    # progress every 10 frames and once at the end
    assert calls[0] == (10, len(frames)) and calls[-1] == (len(frames), len(frames))


def test_frame_gaps_keep_source_indices(moving):
    """Every second frame (as a subsampled source gives them): indices kept, motion of 2 m per step measured."""
    seq, frames = moving
    kept = frames[::2]
    result = ClassicalStereoVO().estimate(_frames_sequence(seq, kept))
    np.testing.assert_array_equal(result.trajectory.frame_indices, [f.index for f in kept])
    t_err, r_err, _ = _end_errors(seq, result.trajectory)
    assert t_err < 2.0 and r_err < 1.5, (t_err, r_err)


@pytest.fixture(scope="module")
def stop_sequence() -> StereoSequence:
    """1 m per frame, then a 60-frame stop (frames 15-74) and away again."""
    return street_sequence(90, 620, 188, speed_m=1.0, stop=(15, 60), seed=6, noise_std=1.5)


def test_stop_drifts_less_than_5cm(stop_sequence):
    frames = list(stop_sequence)
    result = ClassicalStereoVO().estimate(_frames_sequence(stop_sequence, frames))
    pos = result.trajectory.positions
    stop = slice(15, 75)
    drift = np.linalg.norm(pos[stop] - pos[15], axis=1).max()
    assert drift < 0.05, drift
    stationary = [f["stationary"] for f in result.frames]
    assert sum(stationary[15:75]) >= 58
    assert not any(stationary[:10]) and not any(stationary[80:])
    assert all(f["fallback"] == FALLBACK_STATIONARY for f in result.frames if f["stationary"])
    t_err, r_err, _ = _end_errors(stop_sequence, result.trajectory)
    assert t_err < 2.0 and r_err < 1.5, (t_err, r_err)


def test_noise_free_stop_of_identical_frames():
    """A render without noise makes the stop's frames byte-identical: they count as stationary duplicates."""
    seq = street_sequence(40, 620, 188, speed_m=1.0, stop=(12, 15), seed=2, noise_std=0.0)
    result = ClassicalStereoVO().estimate(seq)
    pos = result.trajectory.positions
    assert np.linalg.norm(pos[12:27] - pos[12], axis=1).max() < 0.05
    assert sum(FLAG_DUPLICATE in f["flags"] for f in result.frames) >= 13
    t_err, r_err, _ = _end_errors(seq, result.trajectory)
    assert t_err < 2.0 and r_err < 1.5, (t_err, r_err)


def test_degenerate_frames_are_flagged_and_never_crash(moving):
    seq, frames = moving
    frames = list(frames)
    h, w = frames[0].left.shape[:2]

    def replace(i, left, right):
        frames[i] = StereoFrame(frames[i].index, frames[i].timestamp_s, left, right)

    black = np.zeros((h, w, 3), np.uint8)
    colour = np.empty((h, w, 3), np.uint8)
    colour[:] = (90, 130, 200)
    replace(10, black, black.copy())
    replace(16, colour, colour.copy())
    replace(22, frames[21].left.copy(), frames[21].right.copy())  # duplicated frame
    replace(28, frames[28].left, frames[28].left.copy())  # right is a copy of the left
    replace(34, frames[34].left, black)  # right camera dead
    result = ClassicalStereoVO().estimate(_frames_sequence(seq, frames))
    diag = result.frames
    assert FLAG_UNIFORM in diag[10]["flags"] and diag[10]["fallback"] == FALLBACK_MOTION_PRIOR
    assert FLAG_UNIFORM in diag[16]["flags"] and diag[16]["fallback"] == FALLBACK_MOTION_PRIOR
    assert FLAG_DUPLICATE in diag[22]["flags"] and diag[22]["fallback"] == FALLBACK_STATIONARY
    assert diag[22]["stationary"]
    assert FLAG_RIGHT_EQUALS_LEFT in diag[28]["flags"] and diag[28]["fallback"] == FALLBACK_MOTION_PRIOR
    assert FLAG_UNIFORM in diag[34]["flags"] and diag[34]["fallback"] == FALLBACK_MOTION_PRIOR
    clean = [i for i in range(1, len(frames)) if i not in (10, 16, 22, 28, 34)]
    assert all(not diag[i]["flags"] and diag[i]["fallback"] is None for i in clean), \
        [(i, diag[i]["flags"], diag[i]["fallback"]) for i in clean if diag[i]["flags"] or diag[i]["fallback"]]
    T = result.trajectory.T_world_cam
    assert np.all(np.isfinite(T))
    # predictions never enter the chain: the end pose is as good as without the bad frames
    t_err, r_err, _ = _end_errors(seq, result.trajectory)
    assert t_err < 1.5 and r_err < 1.0, (t_err, r_err)
    # the motion prior predicts about one step of 1 m forward
    step = se3_inverse(T[9]) @ T[10]
    assert 0.8 < np.linalg.norm(step[:3, 3]) < 1.2
    json.dumps(diag)


def test_sequence_that_starts_black(moving):
    seq, frames = moving
    h, w = frames[0].left.shape[:2]
    black = np.zeros((h, w, 3), np.uint8)
    bad = [StereoFrame(i, i / 10.0, black, black) for i in range(3)]
    later = [StereoFrame(3 + i, (3 + i) / 10.0, f.left, f.right) for i, f in enumerate(frames[:6])]
    result = ClassicalStereoVO().estimate(_frames_sequence(seq, bad + later))
    assert len(result.trajectory) == 9
    assert np.all(np.isfinite(result.trajectory.T_world_cam))
    assert all(FLAG_UNIFORM in f["flags"] for f in result.frames[:3])
    assert result.frames[-1]["fallback"] is None and result.frames[-1]["n_inliers"] > 50


def test_unrelated_frame_loses_tracking_then_recovers(moving):
    """A textured frame from another street (a glitch in the source): tracking fails, the prior carries on."""
    seq, frames = moving
    other = street_sequence(1, 620, 188, seed=11)
    alien = next(iter(other))
    frames = list(frames[:25])
    frames[12] = StereoFrame(frames[12].index, frames[12].timestamp_s, alien.left, alien.right)
    result = ClassicalStereoVO().estimate(_frames_sequence(seq, frames))
    diag = result.frames
    assert diag[12]["fallback"] == FALLBACK_MOTION_PRIOR and "tracking_lost" in diag[12]["flags"]
    assert all(d["fallback"] is None for d in diag[15:])
    step = se3_inverse(result.trajectory.T_world_cam[11]) @ result.trajectory.T_world_cam[12]
    assert 0.8 < np.linalg.norm(step[:3, 3]) < 1.2
    assert np.all(np.isfinite(result.trajectory.T_world_cam))


def test_exposure_change_is_tracked_through(moving):
    seq, frames = moving
    dimmed = []
    for i, f in enumerate(frames[:20]):
        gain = 0.6 if i >= 10 else 1.0  # the auto-exposure steps down by 40 %
        dim = lambda img: np.clip(img.astype(np.float32) * gain, 0, 255).astype(np.uint8)  # noqa: E731
        dimmed.append(StereoFrame(f.index, f.timestamp_s, dim(f.left), dim(f.right) if i % 2 else f.right))
    result = ClassicalStereoVO().estimate(_frames_sequence(seq, dimmed))
    assert all(f["fallback"] is None for f in result.frames[1:])
    t_err, _, _ = _end_errors(seq, result.trajectory)
    assert t_err < 2.0


def test_cancel_raises(moving):
    seq, frames = moving
    asked = []

    def should_cancel() -> bool:
        asked.append(1)
        return len(asked) > 5

    with pytest.raises(CancelledError):
        ClassicalStereoVO().estimate(_frames_sequence(seq, frames), should_cancel=should_cancel)
    assert len(asked) == 6


def test_tracker_steps_a_stream(moving):
    seq, frames = moving
    tracker = ClassicalTracker(seq.calibration, ClassicalConfig(max_features=400))
    poses = [tracker.step(f)[0] for f in frames[:8]]
    gt = seq.ground_truth.T_world_cam
    assert np.linalg.norm(poses[-1][:3, 3] - gt[7, :3, 3]) < 0.15


def test_scale_motion():
    T = make_transform(axis_angle_to_matrix([0.0, 0.02, 0.0]), [0.1, 0.0, 1.0])
    half = scale_motion(T, 0.5)
    np.testing.assert_allclose(rotation_angle(half[:3, :3]), 0.01, atol=1e-12)
    np.testing.assert_allclose(half[:3, 3], [0.05, 0.0, 0.5])
    np.testing.assert_allclose(scale_motion(T, 1.0), T, atol=1e-12)
    np.testing.assert_allclose(scale_motion(T, 0.0), np.eye(4), atol=1e-12)


# ------------------------------------------------------------------------ the project's synthetic street world


def _in_memory(seq: StereoSequence) -> StereoSequence:
    frames = list(seq)
    return StereoSequence(seq.calibration, lambda: iter(frames), len(frames), seq.ground_truth, seq.name, seq.info)


def test_synthetic_kitti_like_accuracy():
    """60 frames (about 45 m) of the kitti-like world at half size, no stops, no alignment: loose bounds."""
    seq = _in_memory(make_sequence("kitti-like", frames=60, seed=8, size=(188, 620), stops="none"))
    result = ClassicalStereoVO().estimate(seq)
    t_err, r_err, length = _end_errors(seq, result.trajectory)
    assert length > 30
    assert t_err < 2.0 and r_err < 2.0, (t_err, r_err)
    assert result.info["n_motion_prior"] == 0


def test_synthetic_kitti_like_stop_drifts_less_than_5cm():
    """The kitti-like drive brakes into a 7 s stop (about 65 frames with sensor noise) and drives off again."""
    seq = _in_memory(make_sequence("kitti-like", frames=120, seed=7, size=(188, 620), stops="2:7"))
    still = seq.info["stationary_frames"]  # frames whose pose equals the previous frame's
    first, last = still[0] - 1, still[-1]
    assert last - first + 1 >= 60
    result = ClassicalStereoVO().estimate(seq)
    pos = result.trajectory.positions
    assert np.linalg.norm(pos[first:last + 1] - pos[first], axis=1).max() < 0.05
    assert sum(result.frames[i]["stationary"] for i in range(first, last + 1)) >= 0.95 * (last - first + 1)
    moving = [f["stationary"] for f in result.frames[:first - 3]] + [f["stationary"] for f in result.frames[last + 6:]]
    assert not any(moving)
    t_err, _, _ = _end_errors(seq, result.trajectory)
    assert t_err < 3.0


def test_bench_classical_cli(tmp_path):
    """``tgvo bench classical`` renders into its cache once, times the VO and writes the JSON report."""
    from typer.testing import CliRunner

    from services.cli import build_app

    out = tmp_path / "bench.json"
    args = ["bench", "classical", "--json", str(out), "--frames", "6", "--size", "94x310", "--seed", "3",
            "--cache-dir", str(tmp_path / "cache"), "--no-progress", "--accuracy", "--accuracy-seeds", "4",
            "--accuracy-frames", "8", "--accuracy-size", "310x94"]
    result = CliRunner().invoke(build_app(), args)
    assert result.exit_code == 0, result.output
    report = json.loads(out.read_text())
    assert report["image_size"] == [310, 94] and report["frames"] == 6
    assert report["pairs_per_s"] > 0 and report["opencv_threads"] == 2
    assert [row["seed"] for row in report["accuracy"]] == [4]
    assert report["accuracy"][0]["frames"] == 8
    cached = sorted(p.name for p in (tmp_path / "cache").iterdir())
    assert len(cached) == 2 and not any(".tmp" in name for name in cached)
    stamp = (tmp_path / "cache" / cached[0] / "times.txt").stat().st_mtime_ns
    result = CliRunner().invoke(build_app(), args[:13])  # the speed run only, same cache
    assert result.exit_code == 0, result.output
    assert (tmp_path / "cache" / cached[0] / "times.txt").stat().st_mtime_ns == stamp  # reused, not re-rendered
    assert "accuracy" not in json.loads(out.read_text())
