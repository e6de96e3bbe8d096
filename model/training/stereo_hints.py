"""Stereo hints: disparities from classical semi-global matching (OpenCV's SGBM) for DepthNet's training.

DepthNet learns its depth from the stereo photometric terms alone, and at the ``cpu`` preset's 96x320 it
settles on disparities that the objective itself scores worse than the true ones (docs/accuracy.md, "DepthNet's
depth: the loss or the fit?"): it is stuck in a poor fit, not misled by the loss. A classical matcher run on the
training images at their source resolution reads the kitti-like drives' disparity with a median error under
0.1 px at 96x320 (against DepthNet's +0.39 px at 20-40 m). Following the idea of Watson et al. 2019 ("Self-
supervised monocular depth hints"), :func:`model.training.objective.stereo_terms` pulls DepthNet's disparity
towards such a hint wherever the hint synthesises the view better than DepthNet's own disparity
(``LossConfig.stereo_hints``). The hints need no ground truth: only the rectified stereo pair.

A hint is a width-normalised disparity (pixels over the image width, DepthNet's unit, the same at every
resolution), ``NaN`` where the matcher gives none (occlusions, textureless sky, the left border).
"""

from __future__ import annotations

from collections.abc import Callable

import cv2
import numpy as np

from model.errors import InputError
from model.sequence import StereoSequence

DISPARITY_RANGE_FRACTION = 0.2
"""The matcher searches disparities up to this fraction of the source width (128 px at 640: 1.6 m for the
kitti-like rig), rounded up to a multiple of 16 as SGBM needs."""

BLOCK_SIZE = 3
"""SGBM's matching block, pixels (3 and 5 read the kitti-like drives alike; 3 is finer at edges)."""

HINTS_VERSION = 2
"""Bumped whenever the matching changes, so cached hints of an older matcher are not reused (2: padded border)."""

FULL_COVERAGE = 0.99
"""A network pixel gets a hint only when its whole footprint in the source image has one."""


def _num_disparities(width: int) -> int:
    return 16 * int(np.ceil(DISPARITY_RANGE_FRACTION * width / 16))


def _matcher(width: int) -> cv2.StereoSGBM:
    num_disparities = _num_disparities(width)
    area = 3 * BLOCK_SIZE * BLOCK_SIZE
    return cv2.StereoSGBM_create(minDisparity=0, numDisparities=num_disparities, blockSize=BLOCK_SIZE,
                                 P1=8 * area, P2=32 * area, disp12MaxDiff=1, uniquenessRatio=10,
                                 speckleWindowSize=50, speckleRange=1, mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY)


def _left_disparity_px(matcher: cv2.StereoSGBM, left: np.ndarray, right: np.ndarray) -> np.ndarray:
    """SGBM disparity ``(H,W)`` float32 pixels of the left image, NaN where there is none.

    SGBM leaves the image's first ``numDisparities`` columns without a disparity. Left alone, that band (a fifth
    of the image) would have a hint in the right view and none in the left one, and mirrored training windows
    would see it on the other side: an asymmetry the pose network can learn a yaw from. So both images are
    padded on the left by that many black columns, and a pixel near the border matches any disparity up to its
    own column."""
    pad = matcher.getNumDisparities()
    padded = [cv2.copyMakeBorder(image, 0, 0, pad, 0, cv2.BORDER_CONSTANT, value=0) for image in (left, right)]
    disparity = matcher.compute(*padded)[:, pad:].astype(np.float32) / 16.0  # SGBM returns 1/16 px fixed point
    disparity[disparity <= 0.0] = np.nan
    return disparity


def _to_network_size(disparity_px: np.ndarray, width: int, height: int) -> np.ndarray:
    """Source disparity ``(H,W)`` pixels -> width-normalised ``(height,width)``; area-averaged over the pixels
    with a hint, NaN where part of a network pixel's footprint has none."""
    known = np.isfinite(disparity_px).astype(np.float32)
    normalised = np.where(known > 0, disparity_px, 0.0).astype(np.float32) / disparity_px.shape[1]
    if disparity_px.shape != (height, width):
        interpolation = cv2.INTER_AREA if width < disparity_px.shape[1] else cv2.INTER_LINEAR
        normalised = cv2.resize(normalised, (width, height), interpolation=interpolation)
        known = cv2.resize(known, (width, height), interpolation=interpolation)
    coverage_ok = known >= FULL_COVERAGE
    return np.where(coverage_ok, normalised / np.maximum(known, 1e-6), np.nan).astype(np.float32)


def stereo_hints(left: np.ndarray, right: np.ndarray, width: int, height: int) -> np.ndarray:
    """Hints for both views of one rectified pair.

    Args:
        left, right: ``(H,W,3)`` uint8 images at the source resolution (any size; larger is more precise).
        width, height: the network input size the hints are for.

    Returns:
        ``(2,height,width)`` float32 width-normalised disparities: ``[0]`` of the left view, ``[1]`` of the
        right one (matched as the left view of the mirrored pair), NaN where there is no hint.
    """
    if left.shape != right.shape or left.ndim != 3:
        raise InputError(f"stereo hints need two (H,W,3) images of one size, got {left.shape} and {right.shape}")
    matcher = _matcher(left.shape[1])
    left_view = _left_disparity_px(matcher, left, right)
    mirrored = _left_disparity_px(matcher, np.ascontiguousarray(right[:, ::-1]), np.ascontiguousarray(left[:, ::-1]))
    right_view = mirrored[:, ::-1]
    return np.stack([_to_network_size(left_view, width, height), _to_network_size(right_view, width, height)])


def sequence_hints(sequence: StereoSequence, width: int, height: int,
                   on_frame: Callable[[], None] | None = None) -> np.ndarray:
    """:func:`stereo_hints` of every frame of ``sequence``: ``(n,2,height,width)`` float16 (NaN: none)."""
    hints = []
    for frame in sequence:
        hints.append(stereo_hints(frame.left, frame.right, width, height).astype(np.float16))
        if on_frame:
            on_frame()
    if not hints:
        raise InputError(f"sequence {sequence.name!r} has no frames", code="empty_sequence")
    return np.stack(hints)
