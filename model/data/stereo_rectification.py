"""From two logged camera calibrations to one rectified :class:`~model.camera.StereoCalibration`.

ROS describes each camera of a stereo rig by K, D (raw image), R (rotation into the common rectified frame)
and P (projection of the rectified image). The rectified intrinsics are the left 3x3 of the left P, and
``P[0,3] = -fx * x`` places each camera at ``x`` metres along the rectified x axis of a reference camera,
so the baseline is ``(P_left[0,3] - P_right[0,3]) / fx``; the left camera is not always the reference, so
its Tx need not be 0.

Images that are not rectified yet (a raw topic with distortion, a rotation R, or a K that differs from P)
are remapped with OpenCV's undistort-rectify maps into the image P describes.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from model.camera import StereoCalibration
from model.data.mcap_messages import CameraModel
from model.errors import InputError

FISHEYE_MODELS = ("equidistant", "kannala_brandt", "fisheye")
PINHOLE_MODELS = ("plumb_bob", "rational_polynomial", "radtan", "")


@dataclass
class Rectifier:
    """Remaps a raw image of one camera into its rectified image (same size), with precomputed maps."""

    map1: np.ndarray = field(repr=False)
    map2: np.ndarray = field(repr=False)

    def __call__(self, image: np.ndarray) -> np.ndarray:
        """``(H,W,3)`` uint8 raw image -> ``(H,W,3)`` uint8 rectified image (bilinear)."""
        import cv2

        return cv2.remap(image, self.map1, self.map2, interpolation=cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_CONSTANT)

    @classmethod
    def for_camera(cls, camera: CameraModel, topic: str) -> "Rectifier":
        """Maps for ``camera`` (K, D, R -> P) over its image size."""
        import cv2

        size = (camera.width, camera.height)
        model = camera.distortion_model.lower()
        new_K = camera.P[:, :3]
        if model in FISHEYE_MODELS:
            D = np.zeros(4)
            D[:min(4, camera.D.size)] = camera.D[:4]
            map1, map2 = cv2.fisheye.initUndistortRectifyMap(camera.K, D, camera.R, new_K, size, cv2.CV_16SC2)
        elif model in PINHOLE_MODELS or not camera.is_distorted:
            map1, map2 = cv2.initUndistortRectifyMap(camera.K, camera.D if camera.D.size else None, camera.R,
                                                     new_K, size, cv2.CV_16SC2)
        else:
            raise InputError(f"{topic}: distortion model {camera.distortion_model!r} is not supported "
                             f"(supported: plumb_bob, rational_polynomial, equidistant)", code="bad_calibration")
        return cls(map1, map2)


def needs_rectification(camera: CameraModel) -> bool:
    """True when the raw image differs from the one P describes (distortion, rotation, or K != P[:, :3])."""
    K_P = camera.P[:, :3]
    scale = max(abs(camera.K[0, 0]), 1.0)
    return camera.is_distorted or camera.is_rotated or bool(np.abs(camera.K - K_P).max() > 1e-6 * scale)


def baseline_from_projections(left: CameraModel, right: CameraModel) -> float:
    """``(P_left[0,3] - P_right[0,3]) / fx`` in metres (positive when the right camera is to the right)."""
    return float((left.P[0, 3] - right.P[0, 3]) / left.P[0, 0])


@dataclass
class RectifiedStereo:
    """The rectified rig and what was done to get it.

    Attributes:
        calibration: the rectified stereo calibration of the images the reader yields.
        left, right: rectifiers for the raw images (None when that camera's images are used as they are).
        info: JSON-serialisable facts (baseline source, rectification, warnings).
    """

    calibration: StereoCalibration
    left: Rectifier | None
    right: Rectifier | None
    info: dict[str, Any]


def rectified_stereo(left: CameraModel, right: CameraModel, *, topics: tuple[str, str],
                     rectify: bool | None = None, already_rectified: bool = False,
                     tf_baseline_m: float | None = None, tf_frames: tuple[str, str] | None = None) -> RectifiedStereo:
    """Build the rectified stereo calibration from the two cameras' calibration messages.

    Args:
        left, right: the calibrations of the left and right cameras.
        topics: the calibration topics (for messages).
        rectify: True forces remapping, False never remaps, None decides per camera (:func:`needs_rectification`)
            unless ``already_rectified``.
        already_rectified: the image topics carry rectified images (``image_rect``) whatever D says.
        tf_baseline_m: the left-to-right distance along x from ``/tf_static``, used when P gives none.
        tf_frames: the optical frames that distance was measured between (for the report).

    Raises:
        InputError: a camera is uncalibrated, the two sizes differ, or no positive baseline can be found.
    """
    for camera, topic in ((left, topics[0]), (right, topics[1])):
        if not camera.is_calibrated:
            raise InputError(f"{topic}: the camera is marked uncalibrated (K[0] or P[0] is 0)", code="no_calibration")
        if camera.width <= 0 or camera.height <= 0:
            raise InputError(f"{topic}: calibration for an image of size {camera.width}x{camera.height}",
                             code="bad_calibration")
    if (left.width, left.height) != (right.width, right.height):
        raise InputError(f"left calibration is for {left.width}x{left.height} images, right for "
                         f"{right.width}x{right.height} ({topics[0]}, {topics[1]})", code="size_mismatch")
    info: dict[str, Any] = {"source": "log", "topics": list(topics), "warnings": []}
    fx = float(left.P[0, 0])
    baseline = baseline_from_projections(left, right)
    info["baseline_from_P_m"] = baseline
    info["P_left_tx"], info["P_right_tx"] = float(left.P[0, 3]), float(right.P[0, 3])
    if baseline > 0:
        info["baseline_source"] = "projection matrices"
    elif tf_baseline_m is not None and tf_baseline_m > 0:
        info["baseline_source"] = f"/tf_static between {tf_frames[0]} and {tf_frames[1]}" if tf_frames else "/tf_static"
        info["warnings"].append(f"P gives baseline {baseline:.4g} m; used {tf_baseline_m:.4g} m from /tf_static")
        baseline = float(tf_baseline_m)
    else:
        raise InputError(
            f"stereo baseline from the projection matrices is {baseline:.4g} m (P_left Tx = {left.P[0, 3]:.6g}, "
            f"P_right Tx = {right.P[0, 3]:.6g}, fx = {fx:.6g}; {topics[0]}, {topics[1]}): cameras swapped, "
            "uncalibrated or missing, and no /tf_static transform between the optical frames gives one",
            code="bad_baseline")
    for name, a, b in (("fx", left.P[0, 0], right.P[0, 0]), ("fy", left.P[1, 1], right.P[1, 1]),
                       ("cy", left.P[1, 2], right.P[1, 2]), ("cx", left.P[0, 2], right.P[0, 2])):
        if abs(a - b) > max(0.5, 1e-3 * abs(a)):
            info["warnings"].append(f"left and right rectified {name} differ ({a:.6g} vs {b:.6g})")
    if rectify is None:
        do_left = not already_rectified and needs_rectification(left)
        do_right = not already_rectified and needs_rectification(right)
    else:
        do_left = do_right = bool(rectify)
    info["rectified"] = {"left": do_left, "right": do_right}
    info["distortion_model"] = left.distortion_model
    calibration = StereoCalibration(fx=fx, fy=float(left.P[1, 1]), cx=float(left.P[0, 2]), cy=float(left.P[1, 2]),
                                    baseline_m=baseline, width=left.width, height=left.height)
    return RectifiedStereo(
        calibration=calibration,
        left=Rectifier.for_camera(left, topics[0]) if do_left else None,
        right=Rectifier.for_camera(right, topics[1]) if do_right else None,
        info=info,
    )
