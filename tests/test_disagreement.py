"""Per-frame disagreement between two trajectory estimates (model/disagreement.py)."""

from __future__ import annotations

import numpy as np
import pytest

from api_schemas.jobs import DisagreementSummary
from model.disagreement import compare_trajectories
from model.geometry import axis_angle_to_matrix, make_transform
from model.trajectory import Trajectory


def _straight(n: int, step_m: float = 1.0) -> Trajectory:
    """Camera driving along +z, ``step_m`` per frame (T_world_cam)."""
    T = np.repeat(np.eye(4)[None], n, axis=0)
    T[:, 2, 3] = np.arange(n) * step_m
    return Trajectory.from_poses(T)


def _random_walk(n: int, seed: int) -> Trajectory:
    rng = np.random.default_rng(seed)
    steps = make_transform(axis_angle_to_matrix(rng.normal(0, 0.05, (n - 1, 3))), rng.normal(0, 0.5, (n - 1, 3)))
    return Trajectory.from_relative(steps, np.arange(n) / 10.0, np.arange(n))


def test_identical_trajectories_agree_exactly():
    traj = _random_walk(30, seed=1)
    d = compare_trajectories(traj, traj, threshold_m=0.01, names=("learned", "classical"))
    assert len(d.frame_indices) == 29
    assert np.allclose(d.translation_m, 0, atol=1e-12)
    assert np.allclose(d.rotation_deg, 0, atol=1e-5)
    s = d.summary()
    assert s.n_flagged == 0 and s.flagged_frames == []
    assert s.estimators == ("learned", "classical")


def test_world_frame_does_not_matter():
    """Only relative motions are compared, so a rigid change of the world frame gives zero disagreement."""
    traj = _random_walk(20, seed=2)
    T_other_world = make_transform(axis_angle_to_matrix(np.array([0.3, -1.0, 0.2])), np.array([5.0, -2.0, 9.0]))
    moved = Trajectory(T_other_world @ traj.T_world_cam, traj.timestamps_s, traj.frame_indices)
    d = compare_trajectories(traj, moved, threshold_m=1e-6)
    assert d.translation_m.max() < 1e-9
    assert d.summary().n_flagged == 0


def test_known_translation_and_rotation_disagreement():
    """A 0.3 m extra step at one pair and a 2 degree extra yaw at another are measured exactly."""
    a = _straight(10)
    steps = a.relative_motions().copy()
    steps[4, 2, 3] += 0.3                                    # pair (4, 5): 0.3 m longer step
    steps[7, :3, :3] = axis_angle_to_matrix(np.array([0, np.radians(2.0), 0]))  # pair (7, 8): 2 deg yaw
    b = Trajectory.from_relative(steps, a.timestamps_s, a.frame_indices)
    d = compare_trajectories(a, b, threshold_m=0.1, names=("a", "b"))
    assert d.translation_m[4] == pytest.approx(0.3, abs=1e-12)
    assert d.rotation_deg[7] == pytest.approx(2.0, abs=1e-9)
    assert d.translation_m[7] < 1e-12          # pure rotation about the camera centre: no translation difference
    assert list(d.frame_indices[d.flagged]) == [5]
    s = d.summary()
    assert isinstance(s, DisagreementSummary)
    assert (s.n_pairs, s.n_flagged, s.flagged_frames) == (9, 1, [5])
    assert s.max_translation_m == pytest.approx(0.3)
    assert s.max_rotation_deg == pytest.approx(2.0)
    rows = d.rows()
    assert rows[4] == {"index": 5, "previous_index": 4, "translation_m": pytest.approx(0.3), "rotation_deg": 0.0,
                       "flagged": True}


def test_threshold_is_strict_and_in_metres():
    a = _straight(5, step_m=1.0)
    b = _straight(5, step_m=1.05)          # every step 5 cm longer
    assert compare_trajectories(a, b, threshold_m=0.06).summary().n_flagged == 0
    assert compare_trajectories(a, b, threshold_m=0.04).summary().n_flagged == 4


def test_frames_missing_from_one_estimate_are_bridged():
    """Pairs are formed from the frames both estimates contain; a skipped frame makes one longer pair."""
    a = _straight(8)
    keep = np.array([0, 1, 2, 4, 5, 6, 7])        # b skipped frame 3
    b = a.select(keep)
    d = compare_trajectories(a, b, threshold_m=0.01)
    assert list(d.previous_indices) == [0, 1, 2, 4, 5, 6]
    assert list(d.frame_indices) == [1, 2, 4, 5, 6, 7]
    assert d.translation_m.max() < 1e-12


def test_fewer_than_two_common_frames_gives_empty_result():
    a = Trajectory.from_poses(np.repeat(np.eye(4)[None], 3, axis=0), frame_indices=np.array([0, 1, 2]))
    b = Trajectory.from_poses(np.repeat(np.eye(4)[None], 3, axis=0), frame_indices=np.array([2, 3, 4]))
    s = compare_trajectories(a, b, threshold_m=0.05).summary()
    assert s.n_pairs == 0 and s.n_flagged == 0
    assert s.mean_translation_m is None and s.max_rotation_deg is None


def test_threshold_must_be_positive():
    a = _straight(3)
    with pytest.raises(ValueError, match="threshold_m"):
        compare_trajectories(a, a, threshold_m=0.0)
