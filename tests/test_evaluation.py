"""Known answers of model.evaluation on synthetic trajectories (KITTI segments, alignment, ATE, RPE)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from api_schemas.reports import ALIGNMENT_MODES, EvaluationReport
from model.errors import InputError
from model.evaluation import (
    SEGMENT_LENGTHS_M,
    align_trajectory,
    aligned_in_ground_truth_frame,
    ate_rmse,
    evaluate,
    rpe,
    segment_errors,
    trajectory_distances,
    umeyama_alignment,
)
from model.geometry import axis_angle_to_matrix, euler_to_matrix, make_transform, rotation_angle
from model.trajectory import Trajectory
from tests.trajectory_factory import drive, random_rotation, similarity_applied, straight_line


def _noisy(trajectory: Trajectory, seed: int, rot_std: float = 2e-4, trans_std: float = 0.01) -> Trajectory:
    """Integrate the true motions with a little noise on every step (a realistic drifting estimate)."""
    rng = np.random.default_rng(seed)
    steps = trajectory.relative_motions()
    noise = make_transform(axis_angle_to_matrix(rng.normal(0, rot_std, (len(steps), 3))),
                           rng.normal(0, trans_std, (len(steps), 3)))
    return Trajectory.from_relative(steps @ noise, trajectory.timestamps_s, trajectory.frame_indices)


def _brute_force_segments(gt: Trajectory, pred: Trajectory) -> list[tuple[int, int, float, float, float]]:
    """The KITTI segment definition written as plain loops, as an independent check of the vectorised code."""
    dist = [0.0]
    for a, b in zip(gt.positions[:-1], gt.positions[1:]):
        dist.append(dist[-1] + float(np.linalg.norm(b - a)))
    pred_at = {int(k): T for k, T in zip(pred.frame_indices, pred.T_world_cam)}
    out = []
    for first in range(0, len(gt), 10):
        for L in SEGMENT_LENGTHS_M:
            last = next((i for i in range(first, len(gt)) if dist[i] > dist[first] + L), None)
            if last is None or first not in pred_at or last not in pred_at:
                continue
            d_gt = np.linalg.inv(gt.T_world_cam[first]) @ gt.T_world_cam[last]
            d_pred = np.linalg.inv(pred_at[first]) @ pred_at[last]
            E = np.linalg.inv(d_pred) @ d_gt
            out.append((first, last, L, np.linalg.norm(E[:3, 3]) / L, float(rotation_angle(E[:3, :3])) / L))
    return out


@pytest.fixture(scope="module")
def road() -> Trajectory:
    # 1.07 m per frame: no segment end sits on an exact tie of the path distance
    return drive(1300, step_m=1.07, seed=3)


@pytest.mark.parametrize("mode", ALIGNMENT_MODES)
def test_identical_trajectories_score_zero(road, mode):
    report = evaluate(road, road, mode, name="same")
    assert report.name == "same" and report.alignment == mode
    assert report.n_frames == report.n_gt_frames == 1300
    assert report.n_segments > 500
    assert report.t_err_pct < 1e-9 and report.r_err_deg_per_100m < 1e-6
    assert report.ate_rmse_m < 1e-9 and report.rpe_trans_m < 1e-9 and report.rpe_rot_deg < 1e-5
    assert report.scale == pytest.approx(1.0, abs=1e-9)
    assert report.reason is None
    assert report.path_length_m == pytest.approx(1299 * 1.07, rel=1e-9)


def test_constant_scale_error_gives_its_percentage():
    gt = straight_line(1001, step_m=1.0)
    s = 1.05
    T = gt.T_world_cam.copy()
    T[:, :3, 3] *= s
    report = evaluate(gt, Trajectory(T, gt.timestamps_s, gt.frame_indices), "none")
    # on a 1 m grid the segment of length L ends at L + 1 m, so each has t_err = |s-1| (L+1) / L
    for row in report.per_length:
        assert row.t_err_pct == pytest.approx(abs(s - 1) * 100 * (row.length_m + 1) / row.length_m, rel=1e-9)
    assert report.t_err_pct == pytest.approx(abs(s - 1) * 100, rel=0.01)
    assert report.r_err_deg_per_100m < 1e-9
    assert sum(row.n for row in report.per_length) == report.n_segments
    # the same prediction, scale-aligned, is perfect
    aligned = evaluate(gt, Trajectory(T, gt.timestamps_s, gt.frame_indices), "scale")
    assert aligned.scale == pytest.approx(1 / s, rel=1e-12)
    assert aligned.t_err_pct < 1e-9 and aligned.ate_rmse_m < 1e-9


def test_yaw_drift_per_metre_gives_analytic_rotation_error():
    gt = straight_line(1001, step_m=1.0)
    k = 2e-4  # rad of yaw per metre driven
    yaw = k * np.arange(1001) * 1.0
    T = gt.T_world_cam.copy()
    T[:, :3, :3] = euler_to_matrix(np.stack([np.zeros_like(yaw), yaw, np.zeros_like(yaw)], axis=1))
    report = evaluate(gt, Trajectory(T, gt.timestamps_s, gt.frame_indices))
    for row in report.per_length:  # a segment of length L spans L + 1 m, so it turns by k (L + 1)
        expected = np.degrees(k) * 100 * (row.length_m + 1) / row.length_m
        assert row.r_err_deg_per_100m == pytest.approx(expected, rel=1e-9)
    assert report.r_err_deg_per_100m == pytest.approx(np.degrees(k) * 100, rel=0.01)
    assert report.rpe_rot_deg == pytest.approx(np.degrees(k), rel=1e-6)


def test_sim3_transformed_prediction_is_recovered_by_7dof(road):
    rng = np.random.default_rng(7)
    pred = similarity_applied(road, random_rotation(rng), rng.normal(0, 50, 3), 0.37)
    report = evaluate(road, pred, "7dof")
    assert report.ate_rmse_m < 1e-9
    assert report.t_err_pct < 1e-9 and report.r_err_deg_per_100m < 1e-6
    assert report.scale == pytest.approx(1 / 0.37, rel=1e-9)
    unaligned = evaluate(road, pred, "none")
    assert unaligned.ate_rmse_m > 100 and 50 < unaligned.t_err_pct < 63.0 * 1.01  # |s-1| chord / L


def test_umeyama_recovers_a_random_similarity_and_never_reflects():
    rng = np.random.default_rng(11)
    src = rng.normal(0, 10, (3, 50))
    R, t, s = random_rotation(rng), rng.normal(0, 5, 3), 2.5
    R_est, t_est, s_est = umeyama_alignment(src, s * R @ src + t[:, None], with_scale=True)
    assert np.allclose(R_est, R, atol=1e-9) and np.allclose(t_est, t, atol=1e-9) and s_est == pytest.approx(s)
    R_rigid, _, s_rigid = umeyama_alignment(src, R @ src + t[:, None], with_scale=False)
    assert s_rigid == 1.0 and np.allclose(R_rigid, R, atol=1e-9)
    mirrored = src * np.array([[-1.0], [1.0], [1.0]])
    R_m, _, _ = umeyama_alignment(src, mirrored, with_scale=True)
    assert np.linalg.det(R_m) == pytest.approx(1.0)
    R_one, t_one, s_one = umeyama_alignment(src[:, :1], src[:, :1] + 1.0, with_scale=True)  # degenerate: one point
    assert s_one == 1.0 and np.all(np.isfinite(R_one)) and np.allclose(t_one, 1.0)


@pytest.mark.parametrize("mode", ["scale", "scale_7dof", "6dof", "7dof"])
def test_each_alignment_mode_recovers_a_random_transform_of_its_kind(road, mode):
    rng = np.random.default_rng(abs(hash(mode)) % 1000)
    s = float(rng.uniform(0.2, 5.0)) if mode != "6dof" else 1.0
    if mode in ("scale", "scale_7dof"):
        R, t = np.eye(3), np.zeros(3)
    else:
        R, t = random_rotation(rng), rng.normal(0, 100, 3)
    pred = similarity_applied(road, R, t, s)
    aligned, scale = align_trajectory(road, pred, mode)
    assert scale == pytest.approx(1 / s, rel=1e-9)
    assert np.abs(aligned.T_world_cam - road.T_world_cam).max() < 1e-9


def test_alignment_is_fitted_on_the_shared_frames_only(road):
    pred = similarity_applied(road, np.eye(3), np.zeros(3), 2.0).select(np.arange(100, 600))
    aligned, scale = align_trajectory(road, pred, "scale")
    assert scale == pytest.approx(0.5, rel=1e-12) and len(aligned) == 500


def test_drifting_prediction_matches_the_segment_definition(road):
    pred = _noisy(road, seed=1)
    report = evaluate(road, pred)
    expected = _brute_force_segments(road, pred)
    assert report.n_segments == len(expected) > 0
    assert report.t_err_pct == pytest.approx(100 * np.mean([e[3] for e in expected]), rel=1e-9)
    assert report.r_err_deg_per_100m == pytest.approx(100 * np.degrees(np.mean([e[4] for e in expected])), rel=1e-9)
    got = segment_errors(road, pred)
    assert [(s.first_frame, s.last_frame, s.length_m) for s in got] == [e[:3] for e in expected]
    assert 0 < report.t_err_pct < 20 and report.ate_rmse_m > 0 and report.rpe_trans_m > 0


def test_speed_bins_follow_the_devkit():
    # 1 m per frame at an assumed 10 Hz: a segment of L metres spans L + 2 frames, so ~9.8..9.98 m/s
    gt = straight_line(1001, step_m=1.0)
    report = evaluate(gt, _noisy(gt, seed=2))
    assert [row.speed_kmh for row in report.per_speed] == pytest.approx([8 * 3.6, 10 * 3.6])
    assert all(row.n == report.n_segments for row in report.per_speed)


def test_too_short_trajectory_gives_null_and_a_reason():
    gt = straight_line(60, step_m=1.0)
    report = evaluate(gt, _noisy(gt, seed=3), "7dof")
    assert report.t_err_pct is None and report.r_err_deg_per_100m is None
    assert report.n_segments == 0 and report.per_length == [] and report.per_speed == []
    assert "59.0 m" in report.reason and "100 m" in report.reason
    data = json.loads(report.model_dump_json())
    assert data["t_err_pct"] is None and data["reason"]
    assert report.ate_rmse_m >= 0 and report.rpe_trans_m is not None


def test_single_frame_prediction_does_not_crash(road):
    report = evaluate(road, road.select([5]))
    assert report.n_frames == 1 and report.t_err_pct is None and "1 frame" in report.reason
    assert report.rpe_trans_m is None and report.n_rpe_pairs == 0 and report.ate_rmse_m == 0.0


def test_skipped_frames_are_handled(road):
    rng = np.random.default_rng(5)
    keep = np.sort(rng.choice(np.arange(1, 1300), size=900, replace=False))
    keep = np.concatenate([[0], keep])
    exact = evaluate(road, road.select(keep), "6dof")
    assert exact.n_frames == 901 and exact.n_rpe_pairs == 900
    assert 0 < exact.n_segments < evaluate(road, road).n_segments
    assert exact.t_err_pct < 1e-9 and exact.rpe_trans_m < 1e-9
    pred = _noisy(road, seed=4).select(keep)
    report = evaluate(road, pred)
    assert report.n_segments == len(_brute_force_segments(road, pred))
    assert np.isfinite(report.t_err_pct) and np.isfinite(report.rpe_rot_deg)
    strided = evaluate(road, road.select(np.arange(0, 1300, 3)))  # no consecutive frame pair at all
    assert strided.n_rpe_pairs == 433 and strided.rpe_trans_m < 1e-9


def test_prediction_frames_missing_from_ground_truth_are_named(road):
    T = np.concatenate([road.T_world_cam, road.T_world_cam[-2:]])
    pred = Trajectory.from_poses(T, frame_indices=np.concatenate([road.frame_indices, [1305, 1310]]))
    with pytest.raises(InputError) as info:
        evaluate(road, pred)
    assert "1305" in str(info.value) and "1310" in str(info.value) and "2 prediction frame" in str(info.value)


def test_unknown_alignment_and_empty_prediction_are_input_errors(road):
    with pytest.raises(InputError, match="alignment"):
        evaluate(road, road, "8dof")
    with pytest.raises(InputError, match="no poses"):
        evaluate(road, Trajectory(np.zeros((0, 4, 4)), np.zeros(0), np.zeros(0)))


def test_prediction_is_reexpressed_at_its_first_frame(road):
    """A prediction that starts later, at the identity, scores as if it were anchored on ground truth."""
    tail = road.select(np.arange(200, 1300)).relative_to_first()
    report = evaluate(road, tail)
    assert report.ate_rmse_m < 1e-9 and report.t_err_pct < 1e-9
    assert report.path_length_m == pytest.approx(1099 * 1.07, rel=1e-9)


def test_toolbox_quirk_only_matters_across_gaps_in_a_far_away_world():
    gt = drive(1200, step_m=1.07, seed=8)
    far = similarity_applied(gt, random_rotation(np.random.default_rng(1)), np.array([5e3, 0.0, -2e3]), 1.0)
    pred = _noisy(gt, seed=9)
    contiguous = pred.select(np.arange(100, 1100)).relative_to_first()
    gapped = pred.select(np.concatenate([np.arange(0, 400), np.arange(420, 1200)]))
    # contiguous: identical either way and for any ground-truth world frame
    reference = evaluate(gt, contiguous)
    for world in (gt, far):
        for compatible in (True, False):
            report = evaluate(world, contiguous, toolbox_compatible=compatible)
            assert report.t_err_pct == pytest.approx(reference.t_err_pct, rel=1e-9)
            assert report.n_segments == reference.n_segments
    # with a gap, the default is independent of ground truth's world frame, the toolbox's distances are not
    assert evaluate(far, gapped).t_err_pct == pytest.approx(evaluate(gt, gapped).t_err_pct, rel=1e-9)
    assert evaluate(far, gapped, toolbox_compatible=True).n_segments != evaluate(far, gapped).n_segments


def test_building_blocks(road):
    dist = trajectory_distances(road)
    assert dist.shape == (1300,) and dist[0] == 0 and dist[-1] == pytest.approx(road.path_length_m())
    assert ate_rmse(road, road) == 0.0
    shifted = Trajectory(road.T_world_cam.copy(), road.timestamps_s, road.frame_indices)
    shifted.T_world_cam[:, 0, 3] += 2.0
    assert ate_rmse(road, shifted) == pytest.approx(2.0)
    error = rpe(road, shifted)
    assert error.n_pairs == 1299 and error.trans_m < 1e-9
    view = aligned_in_ground_truth_frame(road, road.select(np.arange(300, 700)).relative_to_first(), "none")
    assert np.abs(view.positions - road.positions[300:700]).max() < 1e-9


def test_report_round_trips_through_json(road):
    report = evaluate(road, _noisy(road, seed=6), "scale")
    again = EvaluationReport.model_validate_json(report.model_dump_json())
    assert again == report
    assert set(json.loads(report.model_dump_json())) >= {
        "alignment", "n_frames", "n_gt_frames", "path_length_m", "t_err_pct", "r_err_deg_per_100m", "reason",
        "ate_rmse_m", "rpe_trans_m", "rpe_rot_deg", "n_segments", "per_length", "per_speed", "scale", "name"}
