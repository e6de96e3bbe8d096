"""Trajectory accuracy: the KITTI odometry metric, ATE and RPE, with optional alignment.

Procedure of :func:`evaluate` (ground truth ``gt`` and prediction ``pred`` are ``T_world_cam`` trajectories,
matched by frame index; every prediction frame must exist in ground truth):

1. Both trajectories are re-expressed relative to the prediction's first frame ``k0``:
   ``T_first_cam = inv(T_world_cam[k0]) @ T_world_cam``, each with its own ``T_world_cam[k0]``.
2. Optional alignment of the prediction to ground truth (see :data:`api_schemas.reports.AlignmentMode`), fitted
   on the camera positions of the prediction's frames.
3. KITTI segments: cumulative ground-truth path distance over *all* ground-truth frames; a start at every 10th
   ground-truth entry; for each length L in 100, 200, ..., 800 m the segment ends at the first ground-truth
   frame whose distance exceeds ``start + L``. A segment counts when its first and last frames are both in
   the prediction. Its error is ``E = inv(inv(P_a) @ P_b) @ (inv(G_a) @ G_b)``; ``t_err = |translation(E)| / L``
   and ``r_err = angle(E) / L``. The totals average over all segments (not over lengths); translation is
   reported in percent, rotation in degrees per 100 m.
4. ATE: RMSE of the position differences of the prediction's frames after steps 1-2, metres.
5. RPE: mean translation (m) and rotation (deg) of ``inv(G_i^-1 G_j) @ (P_i^-1 P_j)`` over successive frames
   ``i, j`` of the prediction.

The numbers match the widely used python KITTI odometry toolbox (kitti-odom-eval, ``kitti_odometry.py``;
checked to 1e-11 on its published examples for KITTI 09/10 in every alignment mode). Its quirks, kept so our
tables compare with published ones unless said otherwise:

* The toolbox re-expresses (step 1) only the ground-truth frames that the prediction contains; the other
  ground-truth frames stay in the original world frame, and the path distances of step 3 are computed on this
  mixture. That cannot change a result when the prediction is contiguous from its first to its last frame
  (segments with an end outside that span cannot count, and distances inside it are unchanged), and every
  result the toolbox can produce is of that kind: its RPE reads ``pred[i + 1]`` and fails on any gap. Across
  gaps the quirk shifts distances by an amount that depends on ground truth's world frame (kilometres for a
  map-frame ground truth), so by default we re-express every ground-truth frame; ``toolbox_compatible=True``
  reproduces the toolbox's distances exactly (e.g. to match the t_err it prints before failing).
* Start frames step over ground-truth *entries* (positions), not frame numbers; a segment whose exact end
  frame is missing from the prediction is dropped (no nearby frame is searched for).
* Speed assumes 10 Hz and counts frames inclusively: ``L / (0.1 * (last - first + 1))`` m/s.
* The ``scale`` mode solves ``s = sum(p . g) / sum(p . p)`` on uncentred positions (after step 1); it can be
  negative. ``scale_7dof`` fits a similarity with Umeyama's method and applies only its scale to translations.
* ATE applies no alignment beyond the chosen mode; with ``none`` it is the drift of the first-frame-anchored
  prediction. RPE is a mean (not an RMSE); the toolbox keeps it in radians internally and prints degrees, as
  we report. It reads ``pred[i + 1]`` and fails on skipped frames; we use successive prediction frames.
* With no segment at all the toolbox reports 0 %; we report ``null`` and a ``reason``.
* Per-length errors average every length that has at least one segment (as the toolbox). Per-speed errors
  follow the official devkit: bins centred on 2, 4, ..., 24 m/s, a segment belongs to each bin within 2 m/s of
  its speed, and bins with fewer than 3 segments are left out; reported in km/h.
* Files with 13 numbers per line are keyed by their leading frame index (see
  :func:`model.trajectory.read_kitti`), 12-number files by line number; frames match on those indices.
* Inverses are general 4x4 inverses (poses in files are only approximately orthonormal), as in the toolbox.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from api_schemas.reports import ALIGNMENT_MODES, EvaluationReport, SegmentErrors, SpeedErrors
from model.errors import InputError
from model.geometry import rotation_angle
from model.trajectory import Trajectory

SEGMENT_LENGTHS_M: tuple[float, ...] = (100.0, 200.0, 300.0, 400.0, 500.0, 600.0, 700.0, 800.0)
"""KITTI segment lengths along the ground-truth path, metres."""

START_STEP = 10
"""A segment starts at every START_STEP-th ground-truth entry."""

ASSUMED_RATE_HZ = 10.0
"""Frame rate the KITTI speed formula assumes."""

SPEED_BINS_MPS: tuple[float, ...] = tuple(float(v) for v in range(2, 25, 2))
"""Centres of the devkit's speed bins, m/s; each bin takes segments within SPEED_BIN_HALF_WIDTH_MPS."""

SPEED_BIN_HALF_WIDTH_MPS = 2.0
MIN_SEGMENTS_PER_SPEED_BIN = 3


@dataclass(frozen=True)
class Segment:
    """One scored KITTI segment.

    Attributes:
        first_frame, last_frame: ground-truth frame indices of its ends.
        length_m: nominal length L (100..800 m).
        t_err: translation error per length, metres per metre (a fraction, not percent).
        r_err: rotation error per length, radians per metre.
        speed_mps: nominal speed ``L / ((last - first + 1) / 10 Hz)``, m/s.
    """

    first_frame: int
    last_frame: int
    length_m: float
    t_err: float
    r_err: float
    speed_mps: float


class RelativePoseError(NamedTuple):
    """Mean error of consecutive-frame motion; None when fewer than two frames are shared."""

    trans_m: float | None
    rot_deg: float | None
    n_pairs: int


# ------------------------------------------------------------------------------------------------ alignment


def umeyama_alignment(src: np.ndarray, dst: np.ndarray, with_scale: bool) -> tuple[np.ndarray, np.ndarray, float]:
    """Least-squares similarity ``dst ~ s * R @ src + t`` (Umeyama 1991).

    Args:
        src: ``(3,N)`` points (e.g. predicted camera positions), metres.
        dst: ``(3,N)`` corresponding points (e.g. ground-truth positions), metres.
        with_scale: fit ``s`` too; otherwise ``s = 1`` (a rigid fit).

    Returns:
        ``(R (3,3), t (3,), s)``: the transform mapping ``src`` coordinates into ``dst`` coordinates. With
        no spread in ``src`` (one point, or all equal) the scale stays 1.
    """
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    if src.shape != dst.shape or src.ndim != 2 or src.shape[1] == 0:
        raise ValueError(f"expected two equal (d,N) point sets with N >= 1, got {src.shape} and {dst.shape}")
    n = src.shape[1]
    mean_src = src.mean(axis=1)
    mean_dst = dst.mean(axis=1)
    src_c = src - mean_src[:, None]
    dst_c = dst - mean_dst[:, None]
    variance_src = float(np.sum(src_c**2)) / n
    covariance = dst_c @ src_c.T / n
    U, singular, Vt = np.linalg.svd(covariance)
    sign = np.ones(len(singular))
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        sign[-1] = -1.0  # reflection -> proper rotation
    R = (U * sign) @ Vt
    s = float(np.sum(singular * sign) / variance_src) if with_scale and variance_src > 0 else 1.0
    t = mean_dst - s * R @ mean_src
    return R, t, s


def _positions_in_both(gt: Trajectory, pred: Trajectory) -> tuple[np.ndarray, np.ndarray]:
    """Camera positions ``(N,3)`` of ground truth and prediction at the frame indices both contain."""
    common, gt_pos, pred_pos = np.intersect1d(gt.frame_indices, pred.frame_indices, return_indices=True)
    if len(common) == 0:
        raise InputError("the prediction and ground truth share no frame index", code="no_common_frames")
    return gt.positions[gt_pos], pred.positions[pred_pos]


def align_trajectory(gt: Trajectory, pred: Trajectory, mode: str) -> tuple[Trajectory, float]:
    """Align ``pred`` to ``gt`` by ``mode``, fitted on the positions of the frames both contain.

    Both trajectories must already be in the same world frame convention (``T_world_cam``). The returned
    prediction keeps all its frames; for ``6dof``/``7dof`` every pose becomes ``T_gtworld_predworld @ T`` (with
    translations first scaled by ``s`` for ``7dof``); ``scale`` and ``scale_7dof`` multiply translations only.

    Returns:
        ``(aligned prediction, scale)`` with ``scale = 1`` for ``none`` and ``6dof``.
    """
    if mode not in ALIGNMENT_MODES:
        raise InputError(f"unknown alignment {mode!r} (choose from {', '.join(ALIGNMENT_MODES)})",
                         code="bad_alignment")
    if mode == "none":
        return Trajectory(pred.T_world_cam.copy(), pred.timestamps_s, pred.frame_indices), 1.0
    gt_xyz, pred_xyz = _positions_in_both(gt, pred)
    T = pred.T_world_cam.copy()
    if mode == "scale":
        denominator = float(np.sum(pred_xyz**2))
        scale = float(np.sum(pred_xyz * gt_xyz)) / denominator if denominator > 0 else 1.0
        T[:, :3, 3] *= scale
        return Trajectory(T, pred.timestamps_s, pred.frame_indices), scale
    R, t, scale = umeyama_alignment(pred_xyz.T, gt_xyz.T, with_scale=mode != "6dof")
    T[:, :3, 3] *= scale
    if mode in ("6dof", "7dof"):
        T_gt_pred = np.eye(4)
        T_gt_pred[:3, :3] = R
        T_gt_pred[:3, 3] = t
        T = T_gt_pred @ T
    return Trajectory(T, pred.timestamps_s, pred.frame_indices), scale


def _positions_of(gt: Trajectory, frame_indices: np.ndarray) -> np.ndarray:
    """Positions in ``gt``'s arrays of ``frame_indices``; InputError naming the frames ground truth lacks."""
    pos = np.searchsorted(gt.frame_indices, frame_indices)
    found = (pos < len(gt)) & (gt.frame_indices[np.minimum(pos, len(gt) - 1)] == frame_indices)
    if not np.all(found):
        missing = np.asarray(frame_indices)[~found]
        shown = ", ".join(str(int(i)) for i in missing[:10]) + (", ..." if len(missing) > 10 else "")
        gt_range = f"{int(gt.frame_indices[0])}..{int(gt.frame_indices[-1])}" if len(gt) else "none"
        raise InputError(f"{len(missing)} prediction frame(s) are not in the ground truth: {shown} "
                         f"(ground-truth frames: {gt_range})", code="frames_not_in_ground_truth")
    return pos


def aligned_for_evaluation(gt: Trajectory, pred: Trajectory, alignment: str = "none",
                           toolbox_compatible: bool = False) -> tuple[Trajectory, Trajectory, float]:
    """Steps 1-2 of the evaluation: re-express both at the prediction's first frame, then align.

    Returns:
        ``(gt_eval, pred_eval, scale)``: ``gt_eval`` holds every ground-truth frame (with
        ``toolbox_compatible`` only the prediction's frames are re-expressed, see the module docstring);
        ``pred_eval`` is the aligned prediction. Both map camera points into the frame of the prediction's
        first camera (``T_first_cam``), up to the alignment.
    """
    if len(pred) == 0:
        raise InputError("the prediction has no poses", code="empty_trajectory")
    if alignment not in ALIGNMENT_MODES:
        raise InputError(f"unknown alignment {alignment!r} (choose from {', '.join(ALIGNMENT_MODES)})",
                         code="bad_alignment")
    pos = _positions_of(gt, pred.frame_indices)
    gt_first_inv = np.linalg.inv(gt.T_world_cam[pos[0]])
    gt_T = gt.T_world_cam.copy()
    if toolbox_compatible:
        gt_T[pos] = gt_first_inv @ gt_T[pos]
    else:
        gt_T = gt_first_inv @ gt_T
    pred_T = np.linalg.inv(pred.T_world_cam[0]) @ pred.T_world_cam
    gt_eval = Trajectory(gt_T, gt.timestamps_s, gt.frame_indices)
    pred_rel = Trajectory(pred_T, pred.timestamps_s, pred.frame_indices)
    pred_eval, scale = align_trajectory(gt_eval, pred_rel, alignment)
    return gt_eval, pred_eval, scale


def aligned_in_ground_truth_frame(gt: Trajectory, pred: Trajectory, alignment: str = "none") -> Trajectory:
    """The evaluated (re-expressed and aligned) prediction, mapped into ground truth's first camera frame.

    Returns poses ``T_gtfirst_cam = inv(G[0]) @ G[k0] @ P_eval``, where ``k0`` is the prediction's first frame:
    draw them with ``gt.relative_to_first()`` to compare several predictions in one figure.
    """
    _, pred_eval, _ = aligned_for_evaluation(gt, pred, alignment)
    pos0 = _positions_of(gt, pred.frame_indices[:1])[0]
    T_gtfirst_k0 = np.linalg.inv(gt.T_world_cam[0]) @ gt.T_world_cam[pos0]
    return Trajectory(T_gtfirst_k0 @ pred_eval.T_world_cam, pred.timestamps_s, pred.frame_indices)


# -------------------------------------------------------------------------------------------------- metrics


def trajectory_distances(trajectory: Trajectory | np.ndarray) -> np.ndarray:
    """Cumulative path length ``(N,)`` metres at each entry (0 at the first), from camera positions."""
    T = trajectory.T_world_cam if isinstance(trajectory, Trajectory) else np.asarray(trajectory, dtype=np.float64)
    if len(T) == 0:
        return np.zeros(0)
    d = np.diff(T[:, :3, 3], axis=0)
    steps = np.sqrt(d[:, 0] ** 2 + d[:, 1] ** 2 + d[:, 2] ** 2)
    return np.concatenate([[0.0], np.cumsum(steps)])


def segment_errors(gt: Trajectory, pred: Trajectory, distances: np.ndarray | None = None,
                   lengths_m: tuple[float, ...] = SEGMENT_LENGTHS_M, step: int = START_STEP,
                   rate_hz: float = ASSUMED_RATE_HZ) -> list[Segment]:
    """Score every KITTI segment whose two ends are both in ``pred`` (step 3 of the module docstring).

    Args:
        gt, pred: trajectories already in a common frame (see :func:`aligned_for_evaluation`).
        distances: ``(len(gt),)`` cumulative ground-truth path, metres (default: from ``gt``).
        lengths_m, step, rate_hz: the KITTI constants (100..800 m, every 10th entry, 10 Hz).

    Returns:
        The segments in order of start frame, then length.
    """
    if len(gt) < 2 or len(pred) < 2:
        return []
    dist = trajectory_distances(gt) if distances is None else np.asarray(distances, dtype=np.float64)
    starts = np.arange(0, len(gt), step)
    lengths = np.asarray(lengths_m, dtype=np.float64)
    first = np.repeat(starts, len(lengths))
    length = np.tile(lengths, len(starts))
    # first entry strictly beyond start + L (distances never decrease)
    last = np.searchsorted(dist, dist[first] + length, side="right")
    keep = last < len(gt)
    first, last, length = first[keep], last[keep], length[keep]
    in_pred_first = np.isin(gt.frame_indices[first], pred.frame_indices)
    in_pred_last = np.isin(gt.frame_indices[last], pred.frame_indices)
    keep = in_pred_first & in_pred_last
    first, last, length = first[keep], last[keep], length[keep]
    if len(first) == 0:
        return []
    frame_first, frame_last = gt.frame_indices[first], gt.frame_indices[last]
    p_first = np.searchsorted(pred.frame_indices, frame_first)
    p_last = np.searchsorted(pred.frame_indices, frame_last)
    delta_gt = np.linalg.inv(gt.T_world_cam[first]) @ gt.T_world_cam[last]
    delta_pred = np.linalg.inv(pred.T_world_cam[p_first]) @ pred.T_world_cam[p_last]
    error = np.linalg.inv(delta_pred) @ delta_gt
    t_err = np.linalg.norm(error[:, :3, 3], axis=1) / length
    r_err = rotation_angle(error[:, :3, :3]) / length
    speed = length / ((frame_last - frame_first + 1) / rate_hz)
    return [Segment(int(a), int(b), float(L), float(te), float(re), float(v))
            for a, b, L, te, re, v in zip(frame_first, frame_last, length, t_err, r_err, speed)]


def ate_rmse(gt: Trajectory, pred: Trajectory) -> float:
    """RMSE in metres of the position differences at the prediction's frames (no alignment done here)."""
    pos = _positions_of(gt, pred.frame_indices)
    diff = gt.positions[pos] - pred.positions
    return float(np.sqrt(np.mean(np.sum(diff**2, axis=1))))


def rpe(gt: Trajectory, pred: Trajectory) -> RelativePoseError:
    """Mean error of the motion between successive prediction frames ``i -> j`` (``T_i_j``).

    For a prediction without skipped frames these are the consecutive frames ``k -> k+1``; where frames are
    skipped, the motion spans the gap. The error of a pair is ``inv(G_i_j) @ P_i_j``; its translation norm
    (metres) and rotation angle (degrees) are averaged.
    """
    if len(pred) < 2:
        return RelativePoseError(None, None, 0)
    pos = _positions_of(gt, pred.frame_indices)
    G = gt.T_world_cam[pos]
    P = pred.T_world_cam
    gt_motion = np.linalg.inv(G[:-1]) @ G[1:]
    pred_motion = np.linalg.inv(P[:-1]) @ P[1:]
    error = np.linalg.inv(gt_motion) @ pred_motion
    trans = np.linalg.norm(error[:, :3, 3], axis=1)
    rot = np.degrees(rotation_angle(error[:, :3, :3]))
    return RelativePoseError(float(trans.mean()), float(rot.mean()), len(error))


def _per_length(segments: list[Segment]) -> list[SegmentErrors]:
    out = []
    for L in sorted({s.length_m for s in segments}):
        group = [s for s in segments if s.length_m == L]
        out.append(SegmentErrors(
            length_m=L, n=len(group),
            t_err_pct=100.0 * float(np.mean([s.t_err for s in group])),
            r_err_deg_per_100m=100.0 * float(np.degrees(np.mean([s.r_err for s in group])))))
    return out


def _per_speed(segments: list[Segment]) -> list[SpeedErrors]:
    out = []
    for centre in SPEED_BINS_MPS:
        group = [s for s in segments if abs(s.speed_mps - centre) < SPEED_BIN_HALF_WIDTH_MPS]
        if len(group) < MIN_SEGMENTS_PER_SPEED_BIN:
            continue
        out.append(SpeedErrors(
            speed_kmh=centre * 3.6, n=len(group),
            t_err_pct=100.0 * float(np.mean([s.t_err for s in group])),
            r_err_deg_per_100m=100.0 * float(np.degrees(np.mean([s.r_err for s in group])))))
    return out


def _no_segment_reason(n_frames: int, path_length_m: float) -> str:
    shortest = min(SEGMENT_LENGTHS_M)
    if n_frames < 2:
        return f"the prediction has {n_frames} frame(s); KITTI segments need at least two"
    if path_length_m <= shortest:
        return (f"the ground-truth path over the predicted frames is {path_length_m:.1f} m, not longer than "
                f"the shortest KITTI segment ({shortest:.0f} m)")
    return (f"no KITTI segment ({shortest:.0f}-{max(SEGMENT_LENGTHS_M):.0f} m, starting every {START_STEP}th "
            "ground-truth frame) has both its first and last frame in the prediction")


def evaluate(gt: Trajectory, pred: Trajectory, alignment: str = "none", name: str | None = None,
             toolbox_compatible: bool = False) -> EvaluationReport:
    """Score ``pred`` against ``gt`` (both ``T_world_cam``, matched by frame index).

    Args:
        gt: ground truth; must contain every frame of ``pred``.
        pred: the estimate; may skip frames and start anywhere.
        alignment: one of ``none``, ``scale``, ``scale_7dof``, ``6dof``, ``7dof``.
        name: label stored in the report.
        toolbox_compatible: reproduce kitti-odom-eval's partial re-expression of ground truth, which only
            matters across gaps in the prediction (module docstring).

    Raises:
        InputError: prediction frames missing from ground truth, an empty prediction, an unknown alignment.
    """
    gt_eval, pred_eval, scale = aligned_for_evaluation(gt, pred, alignment, toolbox_compatible)
    pos = _positions_of(gt, pred.frame_indices)
    span = gt.T_world_cam[pos[0]:pos[-1] + 1]
    path_length = float(trajectory_distances(span)[-1])
    segments = segment_errors(gt_eval, pred_eval, trajectory_distances(gt_eval))
    relative = rpe(gt_eval, pred_eval)
    if segments:
        t_err = 100.0 * float(np.mean([s.t_err for s in segments]))
        r_err = 100.0 * float(np.degrees(np.mean([s.r_err for s in segments])))
        reason = None
    else:
        t_err = r_err = None
        reason = _no_segment_reason(len(pred), path_length)
    return EvaluationReport(
        name=name, alignment=alignment, scale=scale, n_frames=len(pred), n_gt_frames=len(gt),
        path_length_m=path_length, t_err_pct=t_err, r_err_deg_per_100m=r_err, reason=reason,
        n_segments=len(segments), ate_rmse_m=ate_rmse(gt_eval, pred_eval),
        rpe_trans_m=relative.trans_m, rpe_rot_deg=relative.rot_deg, n_rpe_pairs=relative.n_pairs,
        per_length=_per_length(segments), per_speed=_per_speed(segments))
