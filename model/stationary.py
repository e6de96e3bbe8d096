"""Stationary-vehicle detection from consecutive left images.

A vehicle standing still gives images that differ only by sensor noise (and maybe a global exposure change
or a few moving objects). Integrating frame-to-frame motion estimates over a long stop accumulates their
noise into drift, so estimators ask this module first and hold the pose when it says "stationary".

Motion evidence is the **median image displacement** of corners tracked (pyramidal Lucas-Kanade, with a
forward-backward check) from a reference left image to the current one:

* both images are converted to gray, resized to ``working_width`` pixels wide and normalised to a fixed
  mean and standard deviation, so a global gain/offset change (auto exposure) does not read as motion;
* the median ignores a minority of moving objects (a pedestrian, a passing car);
* the reference is the last frame that was judged moving, not simply the previous frame: a vehicle
  creeping forward by a fraction of a pixel per frame accumulates displacement against the reference until
  it crosses the threshold, so slow motion is held back for a few frames, never lost.

Thresholds (all in pixels of the working resolution, 640 px wide by default, i.e. about half of a KITTI image):

* ``max_median_displacement_px = 0.15``: stationary when the median displacement is below it. Tracking noise
  on a still, textured scene with sensor noise of a few grey levels is ~0.01-0.05 px; a car moving at
  walking pace (0.1 m per frame) moves street-scene corners by about a pixel (median).
* ``max_median_parallax_px = 0.12``: with intrinsics, a moving image whose median parallax after removing the
  best pure rotation is below this counts as rotation without translation. Measured on a rendered
  kitti-like stop (seed 1, 620 px wide, two renderings): the settling, pitching camera gives 0.04-0.10 px;
  steps of 0.45-1.1 cm give 0.10-0.16 px, 2 cm 0.14-0.20 px, 5 cm 0.19-0.29 px. Steps of about a centimetre
  may therefore be held, which costs at most that centimetre; a camera creeping forward more slowly builds
  parallax against the position reference until it crosses the threshold. Right after a frame judged moving
  such a step usually reads as moving all the same (``min_translation_share``, below).
* ``min_points = 25``: with fewer tracked corners there is no evidence either way and the detector reports
  "not stationary" (the caller then treats the frame as it would any other: e.g. as a degenerate frame).

**Rotation without translation.** A stopping car's body still pitches on its suspension for a few frames
after the wheels stand still. The image then moves (a near-uniform vertical shift) although the camera
centre does not, and a pose network asked about such a pair answers with a centimetre-scale translation.
Given the camera intrinsics, the detector separates the two: it fits the pure rotation ``R`` that best maps
the reference corners' viewing rays onto the current ones (least squares on unit rays, Kabsch) and measures
the **median parallax**, the residual image distance once that rotation is removed. A rotation moves every
corner by the same homography ``K R K^-1`` whatever its depth; a translation moves near corners more than far
ones, which no rotation explains. Median parallax below ``max_median_parallax_px`` means the camera centre
has not moved: :class:`CameraMotion` ``ROTATING``, where an estimator keeps its rotation and zeroes the
translation.

**The estimator's own step.** The median corner hardly moves on a slow last step before a stop: on rendered
kitti-like stops, steps of 1.3-4.3 cm moved it by 0.08-0.15 px, as much as a settling body or tracking noise
does, so the image test alone held them and lost their length. A pose network reads the whole image, the near
road surface included, and its step tells the two apart. So an estimator with its own frame-to-frame step asks
:func:`confirm_motion`, which keeps a ``STATIONARY`` verdict right after a ``MOVING`` one only when that step is
shorter than ``max_stationary_step_m = 0.005`` (5 mm). Measured with the packaged default checkpoint on
kitti-like drives 1000-1031 (192x640, 240 frames each; its pose path was distilled on 1000-1029): on the 1016
frames judged stationary while the car stood still, the network's step was at most 2.9 mm (99th percentile
1.9 mm); on the 14 judged stationary while the car moved 1.3-4.3 cm, it said 1.0-4.7 cm.

Only the frame after motion is checked: the creep is held back against the still reference, so it shows
only there. A car that brakes gently creeps to the stop over several frames that read stationary, so a
``STATIONARY`` verdict after one the step overruled is checked too, as long as the step is shorter than that
one (a braking car's steps shrink); the chain ends at the first step under the limit. On kitti-like drives
21-26 braked at 1.0 m/s^2 (``python scripts/gentle_stops.py --brake 1.0``) the image called steps of 25.5 and
then 15.5 mm stationary on seeds 23 and 24; the network said 20 and 11, 17 and 14 mm, and both steps are now
integrated. Inside a stop the image verdict stands, so a network that is off on an unfamiliar rig cannot
undo the whole stop. On the malaga-like bench drives, before fine-tuning, the default network says up to
28 cm on frames where the car stands still, and cloud shadows make a "moving" verdict inside a stop now and
then; the frame after it would then be checked against such a step. Reading those lone verdicts with their
neighbours (below) prevents that: with both rules the stops there drift 5.8, 0.1 and 4.1 cm, almost all of
it the network's step on the frame where the car starts off (50, 13 and 32 cm without the hold; the
README's stationary hold table, its history in docs/accuracy.md).
:class:`model.inference.LearnedEstimator` asks :func:`confirm_motion`; TAPE's estimator, whose steps are far
less accurate, keeps the image verdicts alone (read with their neighbours, below). The step cannot overrule
``ROTATING``: a network reads a settling body's pitch as up to a few centimetres of translation, which is why
that verdict exists.

**A lone "moving".** A car that moves keeps moving for more than a frame, so :func:`settle_lone_moving` reads
a ``MOVING`` verdict between two that are not with its neighbours (an estimator can look two frames ahead).
After two ``STATIONARY`` verdicts and before a third it is held as ``STATIONARY``: under moving cloud shadows
(the malaga-like preset's lighting) the tracked corners creep against the still reference over a long stop
until their median crosses the threshold, with a parallax as large as the displacement (0.14-0.19 px), and the
next frame, measured against that one, reads still again. After a ``ROTATING`` verdict, and before one that is
not ``MOVING``, it is held as ``ROTATING``: it is a settling body whose parallax crossed
``max_median_parallax_px`` for one frame. Either way the next pair's ``STATIONARY`` verdict then follows one
that is no longer ``MOVING``, and :func:`confirm_motion` leaves it alone. Measured with the detector alone on
kitti-like drives 1000-1031 and the bench's kitti-like (1, 3, 4) and malaga-like (1, 2) drives: all 5 lone
verdicts between two stationary ones (malaga-like only) and all 18 after a rotating one came while the car
stood still (true steps under 0.05 mm); the 24 after a stationary one and before a rotating one all moved, 0.2
mm to 2.4 cm (mostly the car pulling away), so those stand. The two verdicts before count as the estimator
finally judged them: on a malaga-like drive rendered at 192x256 a car still slowing down reads stationary (6.4
cm), moving (3.9 cm), stationary; the network's step overrules the first, so the second is not lone.

**Pulling away.** A car that has stood still pitches again when it pulls away, and its first steps are too
short to show parallax, so the detector reads ``ROTATING`` after at least two ``STATIONARY`` verdicts as
``MOVING``. On kitti-like drives 1000-1031 13 of the 14 frames judged rotating right after a stationary one
were the car driving off by 1.6-5.5 mm (the network's step lengths within 3 mm of those); the one where it
stood still came after a single stationary frame, a creeping step.

**A slow step into a stop.** The last step before a stop may be 0.5-1.5 cm long, too short to show
``max_median_parallax_px`` of parallax, while the body still pitches slowly; once the wheels stand still the
body swings back by a larger angle in one frame (0.14 degrees per frame on the rendered drives). Both read as
rotation by their parallax, and the network cannot tell them apart (on kitti-like drives it says 1-11 mm on
such still frames).
What does tell them apart is how much of the image motion a rotation explains. Right after a frame judged
moving, the still and position references are both that frame, so both medians come from the same tracks;
a ``ROTATING`` verdict then becomes ``MOVING`` when its median parallax is at least
``min_translation_share = 0.15`` of its median displacement. Measured with the detector alone (this rule off)
on kitti-like drives 1000-1031 (192x640), the bench's kitti-like drives 1, 3, 4 (at 188x620 and at 1241x376)
and its malaga-like drives 1, 2: of the 47 such verdicts, the 32 where the car stood still (true step under
1 mm) had shares of 0.03-0.12; 13 of the 15 where it moved had 0.18-0.73 (4.5 mm to 6.2 cm) and are now
integrated, and two 2.5 mm steps at 0.12 are still held. After a frame judged stationary the parallax may
hold translation that the held pair lost, so the rule waits for a frame whose parallax judged it moving.

Limits: the rendered world brakes every stop at 2.5 m/s^2, so every settling frame swings by about 0.14
degrees. On kitti-like drives 21-26 rendered with gentler braking (90 frames, a 2 s stop at 5.5 s), the
settling frames right after a moving one had shares of 0.09-0.14 at 1.5 m/s^2, but 0.15, 0.19 and 0.25 at
1.0 m/s^2 (the detector alone): two of those three read as moving, and those stops drift 0.39 and 0.68 cm
instead of 0.28 and 0.29 cm (``python scripts/gentle_stops.py --brake 1.0``). When a frame the rule judged
moving still made the next one eligible (commit 8146c96), the rule ran on through the whole settling there,
and those stops drifted 1.17 and 1.35 cm. A pure rotation leaves only tracking noise (about 0.03 px with 2
grey levels of sensor noise): on the test renderer a pitch of 0.04 degrees gives a share of 0.12, 0.03
degrees 0.17, and 0.025 degrees, the least that is not stationary, 0.19.

**A slow step between moves.** A ``ROTATING`` verdict after a pair finally judged ``MOVING`` and before two
more ``MOVING`` ones is a step whose parallax stayed under the threshold while the car drove on either side
(:func:`settle_slow_step`): mostly the second step as a car pulls away, its parallax measured against the
position reference left where the car stood. With the packaged default on the drives above, all 4 such
frames moved (4.0-9.5 mm). Where the next ``MOVING`` verdict is itself lone, :func:`settle_lone_moving` holds
it and the ``ROTATING`` one stands: 6 frames, 5 of them still and one a 2.5 mm step on the malaga-like rig.
:func:`settle_with_neighbours` applies both rules, as the estimators do.

Use :class:`StationaryDetector` for a stream (``update(left) -> bool``, or ``update_motion(left) ->
CameraMotion`` with intrinsics), :func:`motion_evidence` with
:func:`is_stationary` on a pair of images, or :func:`evidence_from_displacements` with :func:`is_stationary`
when the caller already tracks features (the classical VO does).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace
from enum import Enum

import cv2
import numpy as np


@dataclass(frozen=True)
class StationaryConfig:
    """Thresholds and tracker settings of the stationary test (pixels are at ``working_width``).

    Attributes:
        working_width: images are resized to this width (aspect kept) before any analysis, pixels.
        max_median_displacement_px: stationary when the median corner displacement is below this, pixels.
        max_median_parallax_px: rotation without translation when the median residual after removing the best
            pure rotation is below this, pixels (used only when the detector knows the intrinsics).
        min_points: fewest tracked corners that count as evidence.
        max_corners: corners detected in the reference image.
        corner_quality: ``qualityLevel`` of ``cv2.goodFeaturesToTrack`` (relative to the best corner).
        min_corner_distance_px: minimum spacing of reference corners, pixels.
        max_forward_backward_px: a track whose backward track misses its start by more is dropped, pixels.
        max_stationary_step_m: :func:`confirm_motion` overrules a ``STATIONARY`` verdict when the
            estimator's own step is at least this long, metres.
        min_translation_share: a ``ROTATING`` verdict right after a frame judged moving becomes ``MOVING``
            when its median parallax is at least this fraction of its median displacement (a slow step into
            a stop; see :class:`StationaryDetector`).
    """

    working_width: int = 640
    max_median_displacement_px: float = 0.15
    max_median_parallax_px: float = 0.12
    min_points: int = 25
    max_corners: int = 300
    corner_quality: float = 0.01
    min_corner_distance_px: float = 12.0
    max_forward_backward_px: float = 0.5
    max_stationary_step_m: float = 0.005
    min_translation_share: float = 0.15


@dataclass(frozen=True)
class MotionEvidence:
    """How much the image content moved between a reference and a current image.

    Attributes:
        median_displacement_px: median length of the corner displacements, working-resolution pixels
            (``inf`` when nothing could be tracked).
        n_points: corners tracked consistently (forward and backward).
        identical: the two images are byte-identical (a duplicated frame).
        median_parallax_px: median residual after removing the best pure rotation, working-resolution pixels
            (``inf`` when not measured: no intrinsics, or too few corners).
    """

    median_displacement_px: float
    n_points: int
    identical: bool
    median_parallax_px: float = float("inf")


class CameraMotion(Enum):
    """What the image evidence says the camera did between the reference and the current frame."""

    MOVING = "moving"
    """The camera centre moved (or there is no evidence either way)."""
    ROTATING = "rotating"
    """The image moved, but as a pure rotation would move it: the camera centre stayed put."""
    STATIONARY = "stationary"
    """The image did not move."""


_KLT_WINDOW = (21, 21)
_KLT_LEVELS = 3
_KLT_CRITERIA = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01)
_NORMALISED_MEAN = 128.0
_NORMALISED_STD = 48.0


def _to_gray(image: np.ndarray) -> np.ndarray:
    """``(H,W)`` uint8 gray or ``(H,W,3)`` uint8 RGB -> ``(H,W)`` uint8 gray."""
    if image.ndim == 3:
        return cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
    return image


def prepare_image(image: np.ndarray, config: StationaryConfig) -> np.ndarray:
    """Gray, resized to ``config.working_width`` and normalised to a fixed mean/std: ``(h,w)`` uint8.

    ``image`` is ``(H,W)`` uint8 gray or ``(H,W,3)`` uint8 RGB. The normalisation removes a global
    gain and offset, so exposure changes are not mistaken for motion.
    """
    gray = _to_gray(image)
    h, w = gray.shape
    if w != config.working_width:
        new_h = max(1, round(h * config.working_width / w))
        gray = cv2.resize(gray, (config.working_width, new_h), interpolation=cv2.INTER_AREA)
    mean, std = cv2.meanStdDev(gray)
    std = max(float(std[0, 0]), 1.0)
    alpha = _NORMALISED_STD / std
    return cv2.convertScaleAbs(gray, alpha=alpha, beta=_NORMALISED_MEAN - alpha * float(mean[0, 0]))


def detect_corners(prepared: np.ndarray, config: StationaryConfig) -> np.ndarray:
    """Shi-Tomasi corners of a prepared image, ``(N,1,2)`` float32 pixels (possibly ``N = 0``)."""
    corners = cv2.goodFeaturesToTrack(prepared, maxCorners=config.max_corners, qualityLevel=config.corner_quality,
                                      minDistance=config.min_corner_distance_px, blockSize=7)
    if corners is None:
        return np.empty((0, 1, 2), np.float32)
    return corners.astype(np.float32)


def _track(ref: np.ndarray, ref_corners: np.ndarray, cur: np.ndarray,
           config: StationaryConfig) -> tuple[np.ndarray, np.ndarray]:
    """Corners tracked consistently (forward and backward) from ``ref`` to ``cur``: their positions in the
    reference and in the current image, ``(M,2)`` pixels each."""
    if len(ref_corners) == 0:
        return np.empty((0, 2), np.float32), np.empty((0, 2), np.float32)
    fwd, st1, _ = cv2.calcOpticalFlowPyrLK(ref, cur, ref_corners, None, winSize=_KLT_WINDOW,
                                           maxLevel=_KLT_LEVELS, criteria=_KLT_CRITERIA)
    bwd, st2, _ = cv2.calcOpticalFlowPyrLK(cur, ref, fwd, None, winSize=_KLT_WINDOW,
                                           maxLevel=_KLT_LEVELS, criteria=_KLT_CRITERIA)
    fb_error = np.linalg.norm((bwd - ref_corners).reshape(-1, 2), axis=1)
    ok = (st1.ravel() == 1) & (st2.ravel() == 1) & (fb_error < config.max_forward_backward_px)
    return ref_corners.reshape(-1, 2)[ok], fwd.reshape(-1, 2)[ok]


def _unit_rays(points_px: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Unit viewing rays ``(M,3)`` of pixels ``(M,2)`` through intrinsics ``K (3,3)``."""
    homogeneous = np.column_stack([points_px, np.ones(len(points_px))])
    rays = homogeneous @ np.linalg.inv(K).T
    return rays / np.linalg.norm(rays, axis=1, keepdims=True)


def _best_rotation(rays_from: np.ndarray, rays_to: np.ndarray) -> np.ndarray:
    """The rotation ``R (3,3)`` minimising ``sum ||rays_to - R rays_from||^2`` (Kabsch), rays ``(M,3)``."""
    u, _, vt = np.linalg.svd(rays_to.T @ rays_from)
    d = np.sign(np.linalg.det(u @ vt))
    return u @ np.diag([1.0, 1.0, d]) @ vt


def median_parallax_px(ref_px: np.ndarray, cur_px: np.ndarray, K: np.ndarray) -> float:
    """Median image distance (pixels) between ``cur_px`` and ``ref_px`` moved by the best pure rotation.

    ``ref_px``, ``cur_px``: ``(M,2)`` matched pixels (``M >= 3``); ``K (3,3)``: intrinsics of those pixels.
    The rotation is fitted twice, the second time on the corners within three times the first fit's median
    residual (a moving object should not bend it).
    """
    rays_ref, rays_cur = _unit_rays(ref_px, K), _unit_rays(cur_px, K)

    def residuals(R: np.ndarray) -> np.ndarray:
        projected = (rays_ref @ R.T) @ K.T
        in_front = projected[:, 2] > 1e-9
        px = projected[:, :2] / np.where(in_front, projected[:, 2], 1.0)[:, None]
        return np.where(in_front, np.linalg.norm(px - cur_px, axis=1), np.inf)

    first = residuals(_best_rotation(rays_ref, rays_cur))
    inliers = first <= 3.0 * np.median(first) + 1e-6
    if inliers.sum() >= 3:
        first = residuals(_best_rotation(rays_ref[inliers], rays_cur[inliers]))
    return float(np.median(first))


def motion_evidence(reference: np.ndarray, current: np.ndarray,
                    config: StationaryConfig | None = None) -> MotionEvidence:
    """Median corner displacement from ``reference`` to ``current`` (uint8 gray or RGB images, same size)."""
    config = config or StationaryConfig()
    if reference.shape == current.shape and np.array_equal(reference, current):
        return MotionEvidence(0.0, config.min_points, True)
    ref = prepare_image(reference, config)
    cur = prepare_image(current, config)
    ref_px, cur_px = _track(ref, detect_corners(ref, config), cur, config)
    return _evidence(ref_px, cur_px)


def _evidence(ref_px: np.ndarray, cur_px: np.ndarray) -> MotionEvidence:
    """Displacement evidence from matched corners ``(M,2)`` at the working resolution (no parallax)."""
    disp = np.linalg.norm(cur_px - ref_px, axis=1)
    median = float(np.median(disp)) if len(disp) else float("inf")
    return MotionEvidence(median, int(len(disp)), False)


def evidence_from_displacements(displacements_px: np.ndarray, image_width: int,
                                config: StationaryConfig | None = None) -> MotionEvidence:
    """Evidence from displacements an estimator measured itself (e.g. its own feature tracks).

    ``displacements_px (N,)`` are lengths in pixels of an image ``image_width`` pixels wide; they are
    rescaled to the working resolution so the same thresholds apply.
    """
    config = config or StationaryConfig()
    disp = np.asarray(displacements_px, dtype=np.float64) * (config.working_width / image_width)
    median = float(np.median(disp)) if len(disp) else float("inf")
    return MotionEvidence(median, int(len(disp)), False)


def is_stationary(evidence: MotionEvidence, config: StationaryConfig | None = None) -> bool:
    """True when the evidence shows (near-)zero motion: identical images, or enough corners whose median
    displacement is below ``config.max_median_displacement_px``."""
    config = config or StationaryConfig()
    if evidence.identical:
        return True
    enough = evidence.n_points >= config.min_points
    return enough and evidence.median_displacement_px < config.max_median_displacement_px


def classify_motion(evidence: MotionEvidence, config: StationaryConfig | None = None) -> CameraMotion:
    """:data:`CameraMotion.STATIONARY` as :func:`is_stationary`; else ``ROTATING`` when enough corners have a
    median parallax below ``config.max_median_parallax_px``; else ``MOVING``."""
    config = config or StationaryConfig()
    if is_stationary(evidence, config):
        return CameraMotion.STATIONARY
    if evidence.n_points >= config.min_points and evidence.median_parallax_px < config.max_median_parallax_px:
        return CameraMotion.ROTATING
    return CameraMotion.MOVING


def hold_step(T_t_t1: np.ndarray, motion: CameraMotion) -> np.ndarray:
    """An estimated frame-to-frame motion ``(4,4)`` held according to the image evidence: the identity when
    ``STATIONARY``, the rotation alone (zero translation) when ``ROTATING``, unchanged when ``MOVING``."""
    if motion is CameraMotion.STATIONARY:
        return np.eye(4)
    held = np.array(T_t_t1, dtype=np.float64)
    if motion is CameraMotion.ROTATING:
        held[:3, 3] = 0.0
    return held


def confirm_motion(motion: CameraMotion, T_t_t1: np.ndarray, previous: CameraMotion | None,
                   identical: bool = False, config: StationaryConfig | None = None,
                   previous_overruled_m: float | None = None) -> CameraMotion:
    """The detector's verdict on a frame pair, checked against the estimator's own step ``T_t_t1 (4,4)``
    (translation in metres): ``STATIONARY`` becomes ``MOVING`` when the step is at least
    ``config.max_stationary_step_m`` long and the verdict follows motion, unless the two images are
    ``identical`` (a duplicated frame is proof of no motion). It follows motion when ``previous``, the verdict
    on the pair before as the detector gave it (read with its neighbours by :func:`settle_with_neighbours`
    where the caller does), is ``MOVING`` or ``None`` (the first pair), or when this function overruled that
    verdict, whose step was ``previous_overruled_m`` metres long (``None`` where it was not overruled), and this
    step is shorter: a car creeping to a stop. Other verdicts pass unchanged (see the module docstring)."""
    config = config or StationaryConfig()
    T_t_t1 = np.asarray(T_t_t1)
    if T_t_t1.shape != (4, 4):
        raise ValueError(f"expected a (4,4) transform, got {T_t_t1.shape}")
    if motion is not CameraMotion.STATIONARY or identical:
        return motion
    step_m = float(np.linalg.norm(T_t_t1[:3, 3]))
    after_motion = previous in (CameraMotion.MOVING, None) \
        or (previous_overruled_m is not None and step_m < previous_overruled_m)
    if after_motion and step_m >= config.max_stationary_step_m:
        return CameraMotion.MOVING
    return motion


def settle_lone_moving(motion: CameraMotion, before: Sequence[CameraMotion],
                       following: CameraMotion | None) -> CameraMotion:
    """A lone ``MOVING`` verdict read with its neighbours: ``before``, the estimator's final verdicts on the
    pairs before it (oldest first; only the last two count), and ``following``, the detector's verdict on the
    pair after it (``None`` where there is none). After two ``STATIONARY`` verdicts and before another, it
    becomes ``STATIONARY``; after a ``ROTATING`` one, and before one that is not ``MOVING``, it becomes
    ``ROTATING``. Every other verdict stands, among them a ``MOVING`` one after ``STATIONARY`` and before
    ``ROTATING`` (the car pulling away) and one after a single ``STATIONARY`` (a car still slowing down, whose
    last steps the image test may call stationary; see the module docstring)."""
    if motion is not CameraMotion.MOVING or following in (CameraMotion.MOVING, None) or not before:
        return motion
    if following is CameraMotion.STATIONARY and len(before) >= 2 \
            and before[-1] is CameraMotion.STATIONARY and before[-2] is CameraMotion.STATIONARY:
        return CameraMotion.STATIONARY
    if before[-1] is CameraMotion.ROTATING:
        return CameraMotion.ROTATING
    return motion


def settle_slow_step(motion: CameraMotion, previous: CameraMotion | None,
                     following: Sequence[CameraMotion]) -> CameraMotion:
    """A ``ROTATING`` verdict between moves read with its neighbours: ``previous``, the estimator's final verdict
    on the pair before (``None`` for the first pair), and ``following``, the detector's verdicts on the pairs
    after it (oldest first; only the first two count). After a ``MOVING`` verdict and before two more, it
    becomes ``MOVING``: a slow step whose parallax stayed under the threshold, with the car driving on either
    side (see the module docstring). Every other verdict stands."""
    if motion is CameraMotion.ROTATING and previous is CameraMotion.MOVING and len(following) >= 2 \
            and following[0] is CameraMotion.MOVING and following[1] is CameraMotion.MOVING:
        return CameraMotion.MOVING
    return motion


def settle_with_neighbours(motion: CameraMotion, before: Sequence[CameraMotion],
                           following: Sequence[CameraMotion]) -> CameraMotion:
    """The detector's verdict on a pair read with its neighbours, as estimators integrate it: ``before``, their
    final verdicts on the pairs before (oldest first), ``following``, the detector's verdicts on the pairs
    after (oldest first; an empty sequence where there are none). Applies :func:`settle_lone_moving`, which
    changes only ``MOVING`` verdicts, and :func:`settle_slow_step`, which changes only ``ROTATING`` ones."""
    settled = settle_lone_moving(motion, before, following[0] if following else None)
    return settle_slow_step(settled, before[-1] if before else None, following)


NEIGHBOUR_FLAGS = {CameraMotion.MOVING: "lone_moving", CameraMotion.ROTATING: "slow_step"}
"""The flag an estimator sets on a frame whose verdict :func:`settle_with_neighbours` changed, by the
detector's verdict (it changes no other kind)."""


def neighbour_flag_counts(frames: Sequence[dict]) -> dict[str, int]:
    """How many of an estimator's per-frame dicts carry each of :data:`NEIGHBOUR_FLAGS`, keyed
    ``"<flag>_frames"`` (``lone_moving_frames``, ``slow_step_frames``), as the estimators' ``info`` reports them."""
    return {f"{flag}_frames": int(sum(f.get(flag, False) for f in frames)) for flag in NEIGHBOUR_FLAGS.values()}


def scale_intrinsics(K: np.ndarray, from_hw: tuple[int, int], to_hw: tuple[int, int]) -> np.ndarray:
    """Intrinsics ``K (3,3)`` of an ``from_hw`` image for the same image resized to ``to_hw`` (``(h, w)``
    pixels), in the pixel-corner convention of ``cv2.resize``."""
    sy, sx = to_hw[0] / from_hw[0], to_hw[1] / from_hw[1]
    scaled = np.array(K, dtype=np.float64)
    scaled[0, 0], scaled[0, 1], scaled[0, 2] = K[0, 0] * sx, K[0, 1] * sx, (K[0, 2] + 0.5) * sx - 0.5
    scaled[1, 1], scaled[1, 2] = K[1, 1] * sy, (K[1, 2] + 0.5) * sy - 0.5
    return scaled


class StationaryDetector:
    """Streaming motion test: call :meth:`update_motion` (or :meth:`update`) with each left image in order.

    The detector keeps two reference images:

    * the *still* reference, the last frame that was not judged stationary: every new frame's displacement
      is measured against it, so a stop reads as stationary from its second frame on, and a slow creep adds
      up against it until it is seen;
    * the *position* reference, the last frame judged moving: the parallax is measured against it, so a
      camera that keeps its position while pitching over several frames stays ``ROTATING``, and a translation
      too slow to show parallax in one frame adds up until it does.

    Both move to the current frame when it is judged moving (and has enough corners of its own); the still
    reference alone moves when it is judged rotating. A frame that would be judged rotating after two or more
    judged stationary is judged moving (the car is pulling away), but moves the references as a rotating one.
    One that would be judged rotating right after a frame whose parallax judged it moving (both references
    are then that frame) is judged moving when its parallax is at least ``config.min_translation_share`` of
    its displacement (a slow step into a stop); a frame judged moving by that rule does not make the next one
    eligible.
    Frames without texture (black or uniform images) change neither, and never count as stationary.

    Args:
        config: the thresholds.
        K: ``(3,3)`` intrinsics of the images that will be fed (their own resolution). Without them the
            detector never reports :data:`CameraMotion.ROTATING`.

    Attributes:
        last_evidence: the :class:`MotionEvidence` of the latest update (``None`` before the second frame);
            its parallax is measured against the position reference.
    """

    def __init__(self, config: StationaryConfig | None = None, K: np.ndarray | None = None) -> None:
        self.config = config or StationaryConfig()
        self.K = None if K is None else np.asarray(K, dtype=np.float64).reshape(3, 3)
        self.last_evidence: MotionEvidence | None = None
        self._still: _Reference | None = None
        self._position: _Reference | None = None
        self._stationary_run = 0  # consecutive stationary verdicts up to the previous frame
        self._after_parallax = False  # the previous frame's parallax (not a rule) judged it moving

    def reset(self) -> None:
        """Forget the references (e.g. at a sequence boundary)."""
        self.last_evidence = None
        self._still = self._position = None
        self._stationary_run = 0
        self._after_parallax = False

    def update(self, left: np.ndarray) -> bool:
        """Feed the next left image; True if the camera is judged stationary (see :meth:`update_motion`)."""
        return self.update_motion(left) is CameraMotion.STATIONARY

    def update_motion(self, left: np.ndarray) -> CameraMotion:
        """Feed the next left image (``(H,W)`` uint8 gray or ``(H,W,3)`` uint8 RGB) and classify the camera's
        motion (always ``MOVING`` for the first frame)."""
        motion = self._classify(left)
        self._stationary_run = self._stationary_run + 1 if motion is CameraMotion.STATIONARY else 0
        return motion

    def _classify(self, left: np.ndarray) -> CameraMotion:
        """:meth:`update_motion` before its verdict is counted; moves the references."""
        cfg = self.config
        still = self._still
        after_parallax, self._after_parallax = self._after_parallax, False
        if still is not None and still.raw.shape == left.shape and np.array_equal(still.raw, left):
            self.last_evidence = MotionEvidence(0.0, cfg.min_points, True)
            return CameraMotion.STATIONARY
        cur = prepare_image(left, cfg)
        if still is None or len(still.corners) < cfg.min_points or still.prepared.shape != cur.shape:
            self._still = self._position = _Reference(left.copy(), cur, detect_corners(cur, cfg))
            self.last_evidence = None
            return CameraMotion.MOVING
        ref_px, cur_px = _track(still.prepared, still.corners, cur, cfg)
        evidence = _evidence(ref_px, cur_px)
        if self.K is not None and not is_stationary(evidence, cfg):
            if self._position is not still:
                ref_px, cur_px = _track(self._position.prepared, self._position.corners, cur, cfg)
            if len(ref_px) >= cfg.min_points:
                K_working = scale_intrinsics(self.K, left.shape[:2], cur.shape)
                parallax = median_parallax_px(ref_px.astype(np.float64), cur_px.astype(np.float64), K_working)
                evidence = replace(evidence, median_parallax_px=parallax)
        self.last_evidence = evidence
        motion = classify_motion(evidence, cfg)
        self._after_parallax = motion is CameraMotion.MOVING
        if motion is CameraMotion.ROTATING and after_parallax and self._position is still \
                and evidence.median_parallax_px >= cfg.min_translation_share * evidence.median_displacement_px:
            # a slow step into a stop: right after a frame whose parallax showed motion both medians come
            # from the same tracks, and too much of the image motion is left once the best rotation is
            # removed for the camera centre to have stood still
            motion = CameraMotion.MOVING
        if motion is not CameraMotion.STATIONARY:
            corners = detect_corners(cur, cfg)
            if len(corners) >= cfg.min_points:
                self._still = _Reference(left.copy(), cur, corners)
                if motion is CameraMotion.MOVING:
                    self._position = self._still
        if motion is CameraMotion.ROTATING and self._stationary_run >= 2:
            # pulling away: the body pitches before the steps show parallax. The position reference stays,
            # so the next short steps add up against it.
            return CameraMotion.MOVING
        return motion


@dataclass(frozen=True)
class _Reference:
    """A reference frame: the image as fed, prepared (gray, working size, normalised), and its corners."""

    raw: np.ndarray
    prepared: np.ndarray
    corners: np.ndarray
