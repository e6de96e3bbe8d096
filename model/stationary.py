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
* ``min_points = 25``: with fewer tracked corners there is no evidence either way and the detector reports
  "not stationary" (the caller then treats the frame as it would any other: e.g. as a degenerate frame).

Use :class:`StationaryDetector` for a stream (``update(left) -> bool``), :func:`motion_evidence` with
:func:`is_stationary` on a pair of images, or :func:`evidence_from_displacements` with :func:`is_stationary`
when the caller already tracks features (the classical VO does).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass(frozen=True)
class StationaryConfig:
    """Thresholds and tracker settings of the stationary test (pixels are at ``working_width``).

    Attributes:
        working_width: images are resized to this width (aspect kept) before any analysis, pixels.
        max_median_displacement_px: stationary when the median corner displacement is below this, pixels.
        min_points: fewest tracked corners that count as evidence.
        max_corners: corners detected in the reference image.
        corner_quality: ``qualityLevel`` of ``cv2.goodFeaturesToTrack`` (relative to the best corner).
        min_corner_distance_px: minimum spacing of reference corners, pixels.
        max_forward_backward_px: a track whose backward track misses its start by more is dropped, pixels.
    """

    working_width: int = 640
    max_median_displacement_px: float = 0.15
    min_points: int = 25
    max_corners: int = 300
    corner_quality: float = 0.01
    min_corner_distance_px: float = 12.0
    max_forward_backward_px: float = 0.5


@dataclass(frozen=True)
class MotionEvidence:
    """How much the image content moved between a reference and a current image.

    Attributes:
        median_displacement_px: median length of the corner displacements, working-resolution pixels
            (``inf`` when nothing could be tracked).
        n_points: corners tracked consistently (forward and backward).
        identical: the two images are byte-identical (a duplicated frame).
    """

    median_displacement_px: float
    n_points: int
    identical: bool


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


def _track_displacements(ref: np.ndarray, ref_corners: np.ndarray, cur: np.ndarray,
                         config: StationaryConfig) -> np.ndarray:
    """Displacements ``(M,)`` pixels of the corners tracked consistently from ``ref`` to ``cur``."""
    if len(ref_corners) == 0:
        return np.empty(0)
    fwd, st1, _ = cv2.calcOpticalFlowPyrLK(ref, cur, ref_corners, None, winSize=_KLT_WINDOW,
                                           maxLevel=_KLT_LEVELS, criteria=_KLT_CRITERIA)
    bwd, st2, _ = cv2.calcOpticalFlowPyrLK(cur, ref, fwd, None, winSize=_KLT_WINDOW,
                                           maxLevel=_KLT_LEVELS, criteria=_KLT_CRITERIA)
    fb_error = np.linalg.norm((bwd - ref_corners).reshape(-1, 2), axis=1)
    ok = (st1.ravel() == 1) & (st2.ravel() == 1) & (fb_error < config.max_forward_backward_px)
    return np.linalg.norm((fwd - ref_corners).reshape(-1, 2)[ok], axis=1)


def motion_evidence(reference: np.ndarray, current: np.ndarray,
                    config: StationaryConfig | None = None) -> MotionEvidence:
    """Median corner displacement from ``reference`` to ``current`` (uint8 gray or RGB images, same size)."""
    config = config or StationaryConfig()
    if reference.shape == current.shape and np.array_equal(reference, current):
        return MotionEvidence(0.0, config.min_points, True)
    ref = prepare_image(reference, config)
    cur = prepare_image(current, config)
    disp = _track_displacements(ref, detect_corners(ref, config), cur, config)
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


class StationaryDetector:
    """Streaming stationary test: call :meth:`update` with each left image in order.

    The detector keeps a reference image (the last frame judged moving, or the first frame) and compares
    every new frame against it. The reference is replaced by the current frame when the current frame is
    judged moving and has enough corners of its own; it is kept while the vehicle stands still and across
    frames without texture (black or uniform images), which therefore never count as stationary.

    Attributes:
        config: the thresholds.
        last_evidence: the :class:`MotionEvidence` of the latest :meth:`update` (``None`` before the second frame).
    """

    def __init__(self, config: StationaryConfig | None = None) -> None:
        self.config = config or StationaryConfig()
        self.last_evidence: MotionEvidence | None = None
        self._ref_raw: np.ndarray | None = None
        self._ref: np.ndarray | None = None
        self._ref_corners: np.ndarray | None = None

    def reset(self) -> None:
        """Forget the reference (e.g. at a sequence boundary)."""
        self.last_evidence = None
        self._ref_raw = self._ref = self._ref_corners = None

    def _set_reference(self, raw: np.ndarray, prepared: np.ndarray, corners: np.ndarray) -> None:
        self._ref_raw, self._ref, self._ref_corners = raw, prepared, corners

    def update(self, left: np.ndarray) -> bool:
        """Feed the next left image (``(H,W)`` uint8 gray or ``(H,W,3)`` uint8 RGB); True if the camera is
        judged stationary relative to the reference (never for the first frame)."""
        cfg = self.config
        if self._ref_raw is not None and self._ref_raw.shape == left.shape and np.array_equal(self._ref_raw, left):
            self.last_evidence = MotionEvidence(0.0, cfg.min_points, True)
            return True
        cur = prepare_image(left, cfg)
        if self._ref is None or len(self._ref_corners) < cfg.min_points or self._ref.shape != cur.shape:
            self._set_reference(left.copy(), cur, detect_corners(cur, cfg))
            self.last_evidence = None
            return False
        disp = _track_displacements(self._ref, self._ref_corners, cur, cfg)
        median = float(np.median(disp)) if len(disp) else float("inf")
        self.last_evidence = MotionEvidence(median, int(len(disp)), False)
        if is_stationary(self.last_evidence, cfg):
            return True
        corners = detect_corners(cur, cfg)
        if len(corners) >= cfg.min_points:
            self._set_reference(left.copy(), cur, corners)
        return False
