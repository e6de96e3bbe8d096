"""Classical stereo visual odometry with OpenCV: KLT feature tracks, stereo depth, PnP with RANSAC.

For every frame (the *current* frame) the estimator holds a *reference* frame, usually the previous one:
its left image, corners on it and their 3D positions in the reference camera, triangulated from the
reference's stereo pair. One step:

1. **Checks** on the pair: a uniform (or black) image, an exact repeat of the previous pair, a right
   image equal to the left one. Such frames are flagged (``flags``) and never become references.
2. **Temporal tracking**: reference corners are predicted into the current left image with the
   constant-motion prior and refined with pyramidal Lucas-Kanade, from a reference image magnified by each
   corner's predicted scale change (see :meth:`ClassicalTracker._track`). A forward-backward check and a
   photometric-error test (corners on occlusion edges, e.g. roofs against the sky) drop bad tracks.
   Tracking runs on gray images normalised to a fixed mean and spread, so global exposure changes between
   frames (and between the two cameras) do not break it.
3. **Stationary test** (:func:`model.stationary.is_stationary` on the median track displacement): near-zero
   image motion means the vehicle stands still; the pose is held and the reference kept, so a long stop adds
   no drift and a slow creep accumulates against the reference until it is measured.
4. **Pose**: ``cv2.solvePnPRansac`` (AP3P minimal sets) on reference 3D points vs current 2D points gives
   ``T_cur_ref``; Levenberg-Marquardt (``cv2.solvePnPRefineLM``) refines it on the inliers, twice, with
   the inlier set recomputed in between. ``T_world_cur = T_world_ref @ inv(T_cur_ref)``.
5. **Fallback**: when tracking or PnP fails (too few inliers, implausible motion) the pose is predicted with
   the constant-motion prior: the last measured velocity, scaled to the time step.
6. **New reference**: the current frame's inlier tracks, plus fresh Shi-Tomasi corners in the grid cells
   where tracks have thinned out, are matched into the right image with Lucas-Kanade (kept tracks start at
   the disparity predicted from the measured motion and are dropped when they stray from it; rows must
   agree) and triangulated: ``z = fx * baseline / disparity``.

What degenerate frames get:

* ``uniform_image`` (left or right nearly constant, e.g. black) and ``right_equals_left`` (the right image
  is a copy of the left one, so even the left image may come from the wrong camera): the motion prior; the
  reference stays, so the next good frame is measured against the last good one and the prediction does not
  enter the chain of measured motions.
* ``duplicate_frame`` (left and right gray images identical to the previous ones): identical images are zero
  motion evidence, so the frame counts as stationary and the pose is held (``fallback = "stationary"``). If the
  source merely repeated a stale frame while moving, the next distinct frame is measured against the same
  images and its pose is right again: only the repeated frame itself lags by one step.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field
from typing import Any

import cv2
import numpy as np

from model.camera import StereoCalibration
from model.estimator import CancelFn, EstimateResult, ProgressFn, check_cancel
from model.geometry import make_transform, rotation_angle, se3_inverse
from model.sequence import StereoFrame, StereoSequence
from model.stationary import StationaryConfig, evidence_from_displacements, is_stationary
from model.trajectory import Trajectory

FALLBACK_MOTION_PRIOR = "motion_prior"
FALLBACK_STATIONARY = "stationary"

FLAG_UNIFORM = "uniform_image"
FLAG_DUPLICATE = "duplicate_frame"
FLAG_RIGHT_EQUALS_LEFT = "right_equals_left"
FLAG_FEW_FEATURES = "few_features"
FLAG_TRACKING_LOST = "tracking_lost"
FLAG_IMPLAUSIBLE_MOTION = "implausible_motion"

_NORMALISED_MEAN = 128.0
_NORMALISED_STD = 48.0


@dataclass(frozen=True)
class ClassicalConfig:
    """Settings of :class:`ClassicalStereoVO` (pixels are at the sequence's own resolution).

    Attributes:
        max_features: corners kept per reference frame.
        refill_fraction: a grid cell gets fresh corners when its tracks fall below this fraction of its share.
        grid_rows / grid_cols: corners are detected per cell of this grid, each with an equal share of
            ``max_features``, so they spread over the whole image.
        min_feature_distance_px: minimum spacing of corners, pixels.
        corner_quality: ``qualityLevel`` of ``cv2.goodFeaturesToTrack``.
        klt_window_px: Lucas-Kanade window side, pixels.
        klt_levels: pyramid levels above the base image for temporal tracking and for stereo matching of
            fresh corners (3 with an 11 px window reaches about 80 px).
        max_forward_backward_px: a temporal track is dropped when its backward track misses by more, pixels.
        scale_step: temporal tracks are grouped by predicted patch magnification in steps of this fraction
            and tracked from a correspondingly resized reference image (0 disables).
        max_track_error_ratio: a temporal track whose photometric error exceeds this multiple of the frame's
            median track error is dropped (0 disables).
        retrack_fraction: when fewer than this fraction of the reference corners track from the motion
            prior's prediction, tracking is retried from zero motion (sudden stops and starts).
        max_row_error_px: a stereo match is dropped when left and right rows differ by more (rectified), pixels.
        max_disparity_change_px: a kept track is dropped when its new disparity differs from the one predicted
            by the measured motion by more (it sits on an occlusion edge), pixels.
        min_disparity_px / max_disparity_px: stereo matches outside this range are dropped (far / too near).
        ransac_threshold_px: inlier reprojection threshold of the RANSAC and of the refinement, pixels.
        ransac_iterations / ransac_confidence: RANSAC budget.
        min_inliers: fewer PnP inliers means tracking failed (motion prior used).
        max_speed_m_s / max_rotation_deg_s: a measured motion faster than this is implausible (prior used).
        uniform_std: an image whose grey-level standard deviation is below this is "uniform".
        right_equals_left_mad: mean absolute grey difference below which the right image is a copy of the left.
        stationary: thresholds of the stationary test.
        num_threads: ``cv2.setNumThreads`` during :meth:`ClassicalStereoVO.estimate` (None: leave as is).
    """

    max_features: int = 1000
    refill_fraction: float = 0.8
    grid_rows: int = 3
    grid_cols: int = 8
    min_feature_distance_px: float = 10.0
    corner_quality: float = 0.005
    klt_window_px: int = 11
    klt_levels: int = 3
    max_forward_backward_px: float = 0.5
    scale_step: float = 0.04
    max_track_error_ratio: float = 1.5
    retrack_fraction: float = 0.25
    max_row_error_px: float = 1.0
    max_disparity_change_px: float = 0.25
    min_disparity_px: float = 1.0
    max_disparity_px: float = 200.0
    ransac_threshold_px: float = 1.0
    ransac_iterations: int = 200
    ransac_confidence: float = 0.999
    min_inliers: int = 25
    max_speed_m_s: float = 60.0
    max_rotation_deg_s: float = 180.0
    uniform_std: float = 4.0
    right_equals_left_mad: float = 0.5
    stationary: StationaryConfig = field(default_factory=StationaryConfig)
    num_threads: int | None = None

    def to_dict(self) -> dict[str, Any]:
        """JSON view (saved with results)."""
        return asdict(self)


@dataclass
class _Reference:
    """A frame that later frames are measured against.

    Attributes:
        index: source frame index.
        timestamp_s: its capture time, seconds.
        T_world_cam: its pose (camera -> world).
        image: ``(H,W)`` uint8 its normalised left gray image.
        points_2d: ``(N,2)`` float32 left-image corners, pixels.
        points_3d: ``(N,3)`` float64 the same corners in the reference camera frame, metres.
    """

    index: int
    timestamp_s: float
    T_world_cam: np.ndarray
    image: np.ndarray
    points_2d: np.ndarray
    points_3d: np.ndarray


@dataclass
class _Measurement:
    """Outcome of tracking the reference into the current frame.

    Attributes:
        tracked: ``(M,2)`` float32 current positions of the consistent tracks, pixels.
        ref_idx: ``(M,)`` their indices into the reference's points.
        T_cur_ref: measured motion (reference camera -> current camera), or None when PnP failed or was
            not attempted.
        inliers: ``(K,)`` indices into ``tracked`` of the PnP inliers.
    """

    tracked: np.ndarray
    ref_idx: np.ndarray
    T_cur_ref: np.ndarray | None = None
    inliers: np.ndarray = field(default_factory=lambda: np.empty(0, np.int64))


def scale_motion(T_a_b: np.ndarray, factor: float) -> np.ndarray:
    """A motion with the rotation angle and the translation of ``T_a_b`` (4,4) multiplied by ``factor``.

    Rescales a per-step motion to another time step (constant velocity); exact for the rotation, first order
    for the coupling of rotation and translation, which is ample for a frame or two.
    """
    rvec, _ = cv2.Rodrigues(np.ascontiguousarray(T_a_b[:3, :3]))
    R, _ = cv2.Rodrigues(rvec * factor)
    return make_transform(R, T_a_b[:3, 3] * factor)


def normalise_gray(gray: np.ndarray) -> np.ndarray:
    """``(H,W)`` uint8 gray -> the same with a fixed global mean and standard deviation (gain/offset removed)."""
    mean, std = cv2.meanStdDev(gray)
    alpha = _NORMALISED_STD / max(float(std[0, 0]), 1.0)
    return cv2.convertScaleAbs(gray, alpha=alpha, beta=_NORMALISED_MEAN - alpha * float(mean[0, 0]))


def _rt_to_transform(rvec: np.ndarray, tvec: np.ndarray) -> np.ndarray:
    R, _ = cv2.Rodrigues(rvec)
    return make_transform(R, tvec.reshape(3))


class ClassicalTracker:
    """The per-sequence state of the classical VO: feed frames in order to :meth:`step`.

    :class:`ClassicalStereoVO` drives one of these per :meth:`~ClassicalStereoVO.estimate` call; use it
    directly to process a live stream frame by frame.
    """

    def __init__(self, calibration: StereoCalibration, config: ClassicalConfig | None = None) -> None:
        self.calibration = calibration
        self.config = config or ClassicalConfig()
        self.K = calibration.K
        self._ref: _Reference | None = None
        self._prev_pair: tuple[np.ndarray, np.ndarray] | None = None  # previous raw gray images
        self._prev_pose: np.ndarray | None = None
        self._prev_time: float | None = None
        self._velocity_step = np.eye(4)  # the last measured motion T_prev_cur, over _velocity_dt seconds
        self._velocity_dt = 0.1
        w = self.config.klt_window_px
        self._klt_window = (w, w)
        self._klt_criteria = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 20, 0.03)

    # ------------------------------------------------------------------------------------------ helpers

    def _lk(self, img_a: np.ndarray, img_b: np.ndarray, pts: np.ndarray, guess: np.ndarray,
            levels: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Track ``pts (N,2)`` pixels from image a to image b, starting at ``guess (N,2)``.

        Returns the tracked points ``(N,2)`` float32, a mask of the tracks that converged inside image b, and
        the tracks' photometric errors ``(N,)`` (mean absolute grey difference over the window).
        """
        if len(pts) == 0:
            return np.empty((0, 2), np.float32), np.empty(0, bool), np.empty(0, np.float32)
        pts = np.ascontiguousarray(pts, dtype=np.float32).reshape(-1, 1, 2)
        fwd = np.ascontiguousarray(guess, dtype=np.float32).reshape(-1, 1, 2).copy()
        fwd, status, err = cv2.calcOpticalFlowPyrLK(img_a, img_b, pts, fwd, winSize=self._klt_window,
                                                    maxLevel=levels, criteria=self._klt_criteria,
                                                    flags=cv2.OPTFLOW_USE_INITIAL_FLOW)
        fwd = fwd.reshape(-1, 2)
        c = self.calibration
        ok = (status.ravel() == 1) & (fwd[:, 0] >= 0) & (fwd[:, 0] <= c.width - 1) & (fwd[:, 1] >= 0) \
            & (fwd[:, 1] <= c.height - 1)
        return fwd, ok, err.ravel()

    def _consistent(self, img_a: np.ndarray, img_b: np.ndarray, pts_a: np.ndarray, pts_b: np.ndarray) -> np.ndarray:
        """Forward-backward check: tracking ``pts_b`` from image b back to image a lands within
        ``max_forward_backward_px`` of ``pts_a``; returns the mask of consistent pairs."""
        if len(pts_a) == 0:
            return np.empty(0, bool)
        back, ok, _ = self._lk(img_b, img_a, pts_b, pts_a, 1)
        return ok & (np.linalg.norm(back - pts_a, axis=1) < self.config.max_forward_backward_px)

    def _flags(self, left: np.ndarray, right: np.ndarray) -> list[str]:
        """Degenerate-frame flags from the raw gray images ``(H,W)`` uint8 of the current pair."""
        cfg = self.config
        flags = []
        if min(float(cv2.meanStdDev(left)[1][0, 0]), float(cv2.meanStdDev(right)[1][0, 0])) < cfg.uniform_std:
            flags.append(FLAG_UNIFORM)
        if self._prev_pair is not None and np.array_equal(self._prev_pair[0], left) \
                and np.array_equal(self._prev_pair[1], right):
            flags.append(FLAG_DUPLICATE)
        if FLAG_UNIFORM not in flags and cv2.norm(left, right, cv2.NORM_L1) / left.size < cfg.right_equals_left_mad:
            flags.append(FLAG_RIGHT_EQUALS_LEFT)
        return flags

    def _time_step(self, timestamp_s: float) -> float:
        """Seconds since the previous frame (0.1 s when the clock is unusable)."""
        if self._prev_time is None:
            return 0.1
        dt = timestamp_s - self._prev_time
        return float(dt) if np.isfinite(dt) and dt > 0 else 0.1

    def _prior_step(self, dt: float) -> np.ndarray:
        """Constant-velocity prediction ``T_prev_cur`` (current camera -> previous camera) over ``dt`` seconds."""
        return scale_motion(self._velocity_step, dt / self._velocity_dt)

    # ------------------------------------------------------------------------------------------- stages

    def _track(self, ref: _Reference, image: np.ndarray, T_cur_ref_prior: np.ndarray) -> _Measurement:
        """Track the reference corners into the current normalised left ``image``, seeded by the prior motion.

        Driving forward magnifies near patches by ``z_ref / z_cur``; translation-only Lucas-Kanade then
        underestimates their motion (by a few percent on the road right in front of the car), which biases
        the pitch. So the corners are grouped by their predicted magnification (steps of ``scale_step``) and
        each group is tracked from a copy of the reference image resized by that factor.
        """
        cfg = self.config
        X_cur = ref.points_3d @ T_cur_ref_prior[:3, :3].T + T_cur_ref_prior[:3, 3]
        guess = ref.points_2d.copy()
        in_front = X_cur[:, 2] > 0.1
        proj = X_cur[in_front] @ self.K.T
        guess[in_front] = (proj[:, :2] / proj[:, 2:3]).astype(np.float32)
        scale = np.ones(len(guess))
        scale[in_front] = ref.points_3d[in_front, 2] / X_cur[in_front, 2]
        if cfg.scale_step > 0:
            bucket = np.rint(np.log(np.clip(scale, 0.5, 2.0)) / np.log1p(cfg.scale_step)).astype(np.int64)
        else:
            bucket = np.zeros(len(guess), np.int64)
        c = self.calibration
        margin = cfg.klt_window_px
        for b in np.unique(bucket):
            if b == 0:
                continue
            sel = np.flatnonzero(bucket == b)
            f = float((1.0 + cfg.scale_step) ** b)
            offset = np.median(guess[sel] - f * ref.points_2d[sel], axis=0)
            moved = f * ref.points_2d[sel] + offset
            inside = (moved[:, 0] >= margin) & (moved[:, 0] <= c.width - 1 - margin) & \
                     (moved[:, 1] >= margin) & (moved[:, 1] <= c.height - 1 - margin)
            bucket[sel[~inside]] = 0  # would leave the resized canvas: track unscaled
        tracked = np.zeros_like(guess)
        ok = np.zeros(len(guess), bool)
        error = np.zeros(len(guess), np.float32)
        for b in np.unique(bucket):
            sel = np.flatnonzero(bucket == b)
            if b == 0:
                src, pts = ref.image, ref.points_2d[sel]
            else:
                # the reference image magnified by f about a point chosen so the corners land near their guesses
                f = float((1.0 + cfg.scale_step) ** b)
                offset = np.median(guess[sel] - f * ref.points_2d[sel], axis=0)
                A = np.array([[f, 0.0, offset[0]], [0.0, f, offset[1]]])
                src = cv2.warpAffine(ref.image, A, (c.width, c.height), flags=cv2.INTER_LINEAR,
                                     borderMode=cv2.BORDER_REPLICATE)
                pts = (f * ref.points_2d[sel] + offset).astype(np.float32)
            tracked[sel], ok[sel], error[sel] = self._lk(src, image, pts, guess[sel], cfg.klt_levels)
        if cfg.max_track_error_ratio > 0 and ok.any():
            # a window whose content does not move as one (a corner on an occlusion edge, e.g. a roof against
            # the sky) leaves a large photometric error: drop those tracks
            ok &= error <= cfg.max_track_error_ratio * float(np.median(error[ok]))
        # one backward pass for all groups, into the unscaled reference (its small scale bias is far below
        # the check's tolerance)
        ok[ok] &= self._consistent(ref.image, image, ref.points_2d[ok], tracked[ok])
        idx = np.flatnonzero(ok)
        return _Measurement(tracked[idx], idx)

    def _solve_pose(self, ref: _Reference, m: _Measurement, span_s: float, diag: dict[str, Any]) -> None:
        """PnP RANSAC + LM refinement of ``T_cur_ref`` on the tracks ``m`` (filled in place)."""
        cfg = self.config
        if len(m.ref_idx) < cfg.min_inliers:
            diag["flags"].append(FLAG_TRACKING_LOST)
            return
        obj = np.ascontiguousarray(ref.points_3d[m.ref_idx])
        img = np.ascontiguousarray(m.tracked.astype(np.float64))
        success, rvec, tvec, inliers = cv2.solvePnPRansac(
            obj, img, self.K, None, iterationsCount=cfg.ransac_iterations,
            reprojectionError=cfg.ransac_threshold_px, confidence=cfg.ransac_confidence, flags=cv2.SOLVEPNP_AP3P)
        if not success or inliers is None or len(inliers) < cfg.min_inliers:
            diag["n_inliers"] = 0 if inliers is None else int(len(inliers))
            diag["flags"].append(FLAG_TRACKING_LOST)
            return
        inl = inliers.ravel()
        for _ in range(2):
            rvec, tvec = cv2.solvePnPRefineLM(obj[inl], img[inl], self.K, None, rvec, tvec)
            proj, _ = cv2.projectPoints(obj, rvec, tvec, self.K, None)
            err = np.linalg.norm(proj.reshape(-1, 2) - img, axis=1)
            new_inl = np.flatnonzero(err < cfg.ransac_threshold_px)
            if len(new_inl) < cfg.min_inliers:
                break
            inl = new_inl
        diag["n_inliers"] = int(len(inl))
        diag["reprojection_error_px"] = float(np.sqrt(np.mean(err[inl] ** 2)))
        T_cur_ref = _rt_to_transform(rvec, tvec)
        speed = np.linalg.norm(T_cur_ref[:3, 3]) / span_s
        turn = np.degrees(rotation_angle(T_cur_ref[:3, :3])) / span_s
        if speed > cfg.max_speed_m_s or turn > cfg.max_rotation_deg_s:
            diag["flags"].append(FLAG_IMPLAUSIBLE_MOTION)
            return
        m.T_cur_ref = T_cur_ref
        m.inliers = inl

    def _stereo(self, left: np.ndarray, right: np.ndarray, pts: np.ndarray, disp_guess: np.ndarray,
                levels: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Match left-image points ``pts (N,2)`` into the right image, starting ``disp_guess (N,)`` px to the left.

        Returns disparities ``(N,)`` pixels, the mean left/right row ``(N,)`` and a mask of the valid matches
        (tracked, rows agree within ``max_row_error_px``, disparity within the configured range).
        """
        cfg = self.config
        guess = np.array(pts, dtype=np.float32).reshape(-1, 2)
        guess[:, 0] -= disp_guess
        matched, ok, _ = self._lk(left, right, pts, guess, levels)
        disp = (pts[:, 0] - matched[:, 0]).astype(np.float64)
        ok &= np.abs(pts[:, 1] - matched[:, 1]) < cfg.max_row_error_px
        ok &= (disp > cfg.min_disparity_px) & (disp < cfg.max_disparity_px)
        return disp, 0.5 * (pts[:, 1] + matched[:, 1]).astype(np.float64), ok

    def _triangulate(self, pts: np.ndarray, disp: np.ndarray, rows: np.ndarray) -> np.ndarray:
        """Points ``(N,3)`` metres in the left camera from left columns ``pts[:,0]``, disparities and rows."""
        c = self.calibration
        z = c.fx * c.baseline_m / disp
        return np.stack([(pts[:, 0] - c.cx) * z / c.fx, (rows - c.cy) * z / c.fy, z], axis=1)

    def _detect(self, left: np.ndarray, existing: np.ndarray) -> np.ndarray:
        """Fresh Shi-Tomasi corners ``(M,2)`` float32 in the grid cells that hold fewer than their share.

        The image is split into ``grid_rows x grid_cols`` cells with an equal share of ``max_features`` each,
        so corners cover the ground and the sides, not only the most contrasted facade.
        """
        cfg = self.config
        h, w = left.shape
        rows, cols = cfg.grid_rows, cfg.grid_cols
        share = int(np.ceil(cfg.max_features / (rows * cols)))
        cell_h, cell_w = h / rows, w / cols
        counts = np.zeros((rows, cols), np.int64)
        if len(existing):
            r = np.clip((existing[:, 1] / cell_h).astype(np.int64), 0, rows - 1)
            q = np.clip((existing[:, 0] / cell_w).astype(np.int64), 0, cols - 1)
            np.add.at(counts, (r, q), 1)
        mask = np.full((h, w), 255, np.uint8)
        radius = int(cfg.min_feature_distance_px)
        for x, y in existing.astype(np.int32):
            cv2.circle(mask, (int(x), int(y)), radius, 0, -1)
        found = []
        for r in range(rows):
            y0, y1 = int(round(r * cell_h)), int(round((r + 1) * cell_h))
            for q in range(cols):
                want = share - counts[r, q]
                if want < share * (1.0 - cfg.refill_fraction):
                    continue
                x0, x1 = int(round(q * cell_w)), int(round((q + 1) * cell_w))
                corners = cv2.goodFeaturesToTrack(left[y0:y1, x0:x1], maxCorners=int(want),
                                                  qualityLevel=cfg.corner_quality,
                                                  minDistance=cfg.min_feature_distance_px,
                                                  mask=mask[y0:y1, x0:x1], blockSize=5)
                if corners is not None:
                    found.append(corners.reshape(-1, 2) + np.array([x0, y0], np.float32))
        return np.vstack(found).astype(np.float32) if found else np.empty((0, 2), np.float32)

    def _make_reference(self, frame: StereoFrame, pose: np.ndarray, left: np.ndarray, right: np.ndarray,
                        kept_2d: np.ndarray, kept_disp: np.ndarray, kept_rows: np.ndarray) -> _Reference:
        """The current frame as a reference: the kept (already stereo-matched) tracks plus fresh corners.

        ``left``/``right`` are normalised gray images; ``kept_2d (K,2)``, ``kept_disp (K,)`` and
        ``kept_rows (K,)`` describe the kept tracks (pixels).
        """
        new_pts = self._detect(left, kept_2d)
        guess = np.full(len(new_pts), float(np.median(kept_disp)) if len(kept_disp) else 0.0)
        disp, rows, ok = self._stereo(left, right, new_pts, guess, self.config.klt_levels)
        pts = np.vstack([kept_2d.reshape(-1, 2), new_pts[ok]]).astype(np.float32)
        disp = np.concatenate([kept_disp, disp[ok]])
        rows = np.concatenate([kept_rows, rows[ok]])
        return _Reference(frame.index, frame.timestamp_s, pose, left, pts, self._triangulate(pts, disp, rows))

    # --------------------------------------------------------------------------------------------- step

    def step(self, frame: StereoFrame) -> tuple[np.ndarray, dict[str, Any]]:
        """Process the next frame; returns its pose ``T_world_cam`` (4,4) and its diagnostics dict.

        Diagnostics: ``index``, ``n_features`` (corners with depth in the reference after this frame),
        ``n_tracked`` (consistent temporal tracks), ``n_inliers`` (PnP inliers), ``reprojection_error_px``
        (RMS over inliers, None when no pose was measured), ``fallback`` (None | "motion_prior" |
        "stationary"), ``stationary``, ``motion_px`` (median track displacement at the stationary test's
        working resolution, None when not measured), ``flags`` (list of str), ``time_ms``.
        """
        start = time.perf_counter()
        left_raw = cv2.cvtColor(frame.left, cv2.COLOR_RGB2GRAY)
        right_raw = cv2.cvtColor(frame.right, cv2.COLOR_RGB2GRAY)
        dt = self._time_step(frame.timestamp_s)
        diag: dict[str, Any] = {"index": int(frame.index), "n_features": 0, "n_tracked": 0, "n_inliers": 0,
                                "reprojection_error_px": None, "fallback": None, "stationary": False,
                                "motion_px": None, "flags": self._flags(left_raw, right_raw)}
        first = self._prev_pose is None
        prev_pose = np.eye(4) if first else self._prev_pose
        if FLAG_DUPLICATE in diag["flags"]:
            pose = prev_pose
            diag["stationary"] = True
            diag["fallback"] = FALLBACK_STATIONARY
        elif FLAG_UNIFORM in diag["flags"] or FLAG_RIGHT_EQUALS_LEFT in diag["flags"]:
            pose = prev_pose if first else prev_pose @ self._prior_step(dt)
            if not first:
                diag["fallback"] = FALLBACK_MOTION_PRIOR
        else:
            pose = self._good_frame(frame, normalise_gray(left_raw), normalise_gray(right_raw), dt, prev_pose,
                                    first, diag)
        diag["n_features"] = 0 if self._ref is None else int(len(self._ref.points_3d))
        self._prev_pair = (left_raw, right_raw)
        self._prev_pose = pose
        self._prev_time = frame.timestamp_s
        diag["time_ms"] = (time.perf_counter() - start) * 1000.0
        return pose, diag

    def _good_frame(self, frame: StereoFrame, left: np.ndarray, right: np.ndarray, dt: float,
                    prev_pose: np.ndarray, first: bool, diag: dict[str, Any]) -> np.ndarray:
        """Pose of a frame that passed the checks (held, measured or predicted); updates the reference."""
        cfg = self.config
        pose = prev_pose if first else prev_pose @ self._prior_step(dt)
        ref = self._ref
        if ref is None:
            if not first:
                diag["fallback"] = FALLBACK_MOTION_PRIOR
            self._ref = self._make_reference(frame, pose, left, right, np.empty((0, 2), np.float32),
                                             np.empty(0), np.empty(0))
            return pose
        span = frame.timestamp_s - ref.timestamp_s
        span = float(span) if np.isfinite(span) and span > 0 else dt
        if len(ref.points_3d) < cfg.min_inliers:
            diag["flags"].append(FLAG_FEW_FEATURES)
            m = _Measurement(np.empty((0, 2), np.float32), np.empty(0, np.int64))
        else:
            T_ref_cur_prior = scale_motion(self._velocity_step, span / self._velocity_dt)
            m = self._track(ref, left, se3_inverse(T_ref_cur_prior))
            if len(m.ref_idx) < max(cfg.min_inliers, cfg.retrack_fraction * len(ref.points_3d)):
                # the prior may be wrong (sudden stop or start): seed the tracks with zero motion instead
                m_still = self._track(ref, left, np.eye(4))
                if len(m_still.ref_idx) > len(m.ref_idx):
                    m = m_still
            diag["n_tracked"] = int(len(m.ref_idx))
            evidence = evidence_from_displacements(np.linalg.norm(m.tracked - ref.points_2d[m.ref_idx], axis=1),
                                                   self.calibration.width, cfg.stationary)
            if evidence.n_points:
                diag["motion_px"] = evidence.median_displacement_px
            if is_stationary(evidence, cfg.stationary):
                diag["stationary"] = True
                diag["fallback"] = FALLBACK_STATIONARY
                self._velocity_step, self._velocity_dt = np.eye(4), dt
                return prev_pose
            self._solve_pose(ref, m, span, diag)
        kept_2d = np.empty((0, 2), np.float32)
        kept_disp = kept_rows = np.empty(0)
        if m.T_cur_ref is not None:
            c = self.calibration
            inl_idx = m.ref_idx[m.inliers]
            kept_2d = m.tracked[m.inliers]
            X_cur = ref.points_3d[inl_idx] @ m.T_cur_ref[:3, :3].T + m.T_cur_ref[:3, 3]
            predicted = c.fx * c.baseline_m / np.maximum(X_cur[:, 2], 0.1)
            kept_disp, kept_rows, ok = self._stereo(left, right, kept_2d, predicted, 1)
            # a corner whose depth does not follow the motion sits on an occlusion edge (a T-junction of a
            # near and a far surface slides along both): drop it
            ok &= np.abs(kept_disp - predicted) < cfg.max_disparity_change_px
            kept_2d, kept_disp, kept_rows = kept_2d[ok], kept_disp[ok], kept_rows[ok]
            T_ref_cur = se3_inverse(m.T_cur_ref)
            pose = ref.T_world_cam @ T_ref_cur
            self._velocity_step, self._velocity_dt = T_ref_cur, span
        else:
            diag["fallback"] = FALLBACK_MOTION_PRIOR
        new_ref = self._make_reference(frame, pose, left, right, kept_2d, kept_disp, kept_rows)
        if len(new_ref.points_3d) >= cfg.min_inliers or len(ref.points_3d) < cfg.min_inliers:
            self._ref = new_ref
        return pose


class ClassicalStereoVO:
    """Classical stereo VO estimator (see the module docstring); implements :class:`model.estimator.Estimator`."""

    name = "classical"

    def __init__(self, config: ClassicalConfig | None = None) -> None:
        self.config = config or ClassicalConfig()

    def estimate(self, sequence: StereoSequence, progress: ProgressFn | None = None,
                 should_cancel: CancelFn | None = None) -> EstimateResult:
        """Run over ``sequence``: trajectory ``T_world_cam`` (frame 0 at the identity) and per-frame diagnostics.

        Calls ``progress(done, total)`` every 10 frames and at the end; raises
        :class:`~model.errors.CancelledError` as soon as ``should_cancel()`` returns True (checked every frame).
        """
        old_threads = cv2.getNumThreads()
        if self.config.num_threads is not None:
            cv2.setNumThreads(self.config.num_threads)
        try:
            return self._run(sequence, progress, should_cancel)
        finally:
            if self.config.num_threads is not None:
                cv2.setNumThreads(old_threads)

    def _run(self, sequence: StereoSequence, progress: ProgressFn | None,
             should_cancel: CancelFn | None) -> EstimateResult:
        tracker = ClassicalTracker(sequence.calibration, self.config)
        total = sequence.length
        poses, stamps, indices, frames = [], [], [], []
        start = time.perf_counter()
        check_cancel(should_cancel)
        for frame in sequence:
            check_cancel(should_cancel)
            pose, diag = tracker.step(frame)
            poses.append(pose)
            stamps.append(frame.timestamp_s)
            indices.append(frame.index)
            frames.append(diag)
            if progress is not None and len(frames) % 10 == 0:
                progress(len(frames), total)
        elapsed = time.perf_counter() - start
        if progress is not None:
            progress(len(frames), total)
        fallbacks = [f["fallback"] for f in frames]
        info = {
            "estimator": self.name,
            "config": self.config.to_dict(),
            "n_frames": len(frames),
            "n_motion_prior": fallbacks.count(FALLBACK_MOTION_PRIOR),
            "n_stationary": sum(1 for f in frames if f["stationary"]),
            "seconds": elapsed,
            "pairs_per_s": len(frames) / elapsed if elapsed > 0 else None,
        }
        T = np.array(poses).reshape(-1, 4, 4)
        if len(T):
            T = se3_inverse(T[0]) @ T
        return EstimateResult(Trajectory(T, np.array(stamps, float), np.array(indices, np.int64)), frames, info)
