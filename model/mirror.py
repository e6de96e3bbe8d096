"""The mirrored world (``x -> -x``): mirrored training windows and test-time mirror averaging.

Both are beyond the seed paper (monodepth flips its training pairs and averages flipped disparities). A
stereo rig seen in a mirror is again a stereo rig: flip both images of each camera horizontally and the
flipped right camera becomes the left camera of the mirrored rig (intrinsics ``cx' = W - 1 - cx``). The
``cpu`` preset mirrors half its training windows this way (:func:`model.training.data.mirror_window`).

At test time (``LearnedEstimator(mirror_average=True)``) the pose network also runs on the mirrored pair and
predicts the mirrored rig's left-camera motion ``P``. Undoing the mirror, ``T_right = M P M`` with
``M = diag(-1, 1, 1, 1)``, and moving it through the rig, ``T_left = T_left_right T_right T_left_right^-1``,
gives a second reading of the left camera's motion. Its mean with the direct one
(:func:`model.geometry.average_motions`) cancels whatever the network reads differently in left and right
turns, and partly their independent errors, for twice the pose network's time.
"""

from __future__ import annotations

import numpy as np

from model.geometry import make_transform, se3_inverse

MIRROR_X = np.diag([-1.0, 1.0, 1.0, 1.0])
"""``M``: the mirror ``x -> -x`` as a ``(4,4)`` matrix (its own inverse)."""


def mirrored_intrinsics(K: np.ndarray, width: int) -> np.ndarray:
    """``K (3,3)`` pixels of an image ``width`` pixels wide -> intrinsics of the horizontally flipped image
    (``cx' = width - 1 - cx``; pixel centres at integers)."""
    K_mirrored = np.array(K, dtype=np.float64, copy=True)
    K_mirrored[0, 2] = width - 1 - K_mirrored[0, 2]
    return K_mirrored


def mirrored_motion_from_left(T_left: np.ndarray, baseline_m: float) -> np.ndarray:
    """The mirrored rig's left-camera motion ``(...,4,4)`` from the left camera's ``T_t_t1 (...,4,4)``: the inverse
    of :func:`left_motion_from_mirrored` (what a mirrored training window's pose is)."""
    T_left_right = make_transform(np.eye(3), np.array([baseline_m, 0.0, 0.0]))
    T_right = se3_inverse(T_left_right) @ np.asarray(T_left, dtype=np.float64) @ T_left_right
    return MIRROR_X @ T_right @ MIRROR_X


def left_motion_from_mirrored(T_mirrored: np.ndarray, baseline_m: float) -> np.ndarray:
    """The left camera's ``T_t_t1 (...,4,4)`` from the mirrored rig's left-camera motion ``(...,4,4)``.

    Args:
        T_mirrored: motion of the mirrored rig's left camera (the flipped right camera), metres.
        baseline_m: the rig's baseline; the right camera sits ``baseline_m`` along the left camera's +x.
    """
    T_right = MIRROR_X @ np.asarray(T_mirrored, dtype=np.float64) @ MIRROR_X
    T_left_right = make_transform(np.eye(3), np.array([baseline_m, 0.0, 0.0]))
    return T_left_right @ T_right @ se3_inverse(T_left_right)
