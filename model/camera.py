"""Rectified stereo calibration.

A rectified stereo rig is described by one pinhole intrinsic matrix shared by both cameras, the image size
and the baseline: the right camera sits ``baseline_m`` metres along the left camera's +x axis, so
``T_left_right`` is a pure translation ``[baseline_m, 0, 0]`` and a point at depth ``z`` metres has
disparity ``fx * baseline_m / z`` pixels (left x minus right x).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from model.errors import InputError


@dataclass(frozen=True)
class StereoCalibration:
    """Intrinsics (pixels) and baseline (metres) of a rectified stereo pair.

    Attributes:
        fx, fy, cx, cy: pinhole intrinsics of both rectified cameras, pixels.
        baseline_m: distance from the left to the right optical centre along left +x, metres (> 0).
        width, height: image size in pixels.
    """

    fx: float
    fy: float
    cx: float
    cy: float
    baseline_m: float
    width: int
    height: int

    def __post_init__(self) -> None:
        for name in ("fx", "fy", "cx", "cy", "baseline_m"):
            value = getattr(self, name)
            if not np.isfinite(value):
                raise InputError(f"calibration {name} is not a finite number: {value!r}", code="bad_calibration")
        if self.fx <= 0 or self.fy <= 0:
            raise InputError(f"calibration focal lengths must be > 0, got fx={self.fx}, fy={self.fy}",
                             code="bad_calibration")
        if self.baseline_m <= 0:
            raise InputError(
                f"stereo baseline must be > 0 m, got {self.baseline_m} (cameras swapped, uncalibrated or missing?)",
                code="bad_baseline",
            )
        if self.width <= 0 or self.height <= 0:
            raise InputError(f"image size must be positive, got {self.width}x{self.height}", code="bad_calibration")

    @property
    def K(self) -> np.ndarray:
        """3x3 intrinsic matrix (pixels)."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def T_left_right(self) -> np.ndarray:
        """4x4 transform mapping right-camera points into the left camera frame."""
        T = np.eye(4)
        T[0, 3] = self.baseline_m
        return T

    def projection_matrices(self) -> tuple[np.ndarray, np.ndarray]:
        """KITTI-style 3x4 projections ``(P_left, P_right)`` with the left camera as reference.

        ``P_right[0, 3] = -fx * baseline_m``, as in KITTI's ``calib.txt`` and ROS CameraInfo.
        """
        P_left = np.hstack([self.K, np.zeros((3, 1))])
        P_right = P_left.copy()
        P_right[0, 3] = -self.fx * self.baseline_m
        return P_left, P_right

    def disparity_from_depth(self, depth_m: np.ndarray) -> np.ndarray:
        """Disparity in pixels for metric depth (any shape); 0 where depth is not positive."""
        depth_m = np.asarray(depth_m, dtype=np.float64)
        with np.errstate(divide="ignore"):
            return np.where(depth_m > 0, self.fx * self.baseline_m / np.where(depth_m > 0, depth_m, 1.0), 0.0)

    def scaled_to(self, width: int, height: int) -> "StereoCalibration":
        """The calibration of the same rig with images resized to ``width x height`` pixels.

        Uses the pixel-corner convention of cv2.resize: ``cx' = (cx + 0.5) * sx - 0.5``.
        """
        sx = width / self.width
        sy = height / self.height
        return StereoCalibration(
            fx=self.fx * sx,
            fy=self.fy * sy,
            cx=(self.cx + 0.5) * sx - 0.5,
            cy=(self.cy + 0.5) * sy - 0.5,
            baseline_m=self.baseline_m,
            width=int(width),
            height=int(height),
        )

    def to_dict(self) -> dict:
        """Plain-JSON view (also the ``calibration.json`` of the folder layout)."""
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict, width: int | None = None, height: int | None = None) -> "StereoCalibration":
        """Build from a mapping with ``fx, fy, cx, cy, baseline`` (or ``baseline_m``) and optional size.

        ``width``/``height`` given here fill in a size the mapping lacks (e.g. read from the first image).
        """
        try:
            baseline = data["baseline_m"] if "baseline_m" in data else data["baseline"]
            return cls(
                fx=float(data["fx"]),
                fy=float(data["fy"]),
                cx=float(data["cx"]),
                cy=float(data["cy"]),
                baseline_m=float(baseline),
                width=int(data.get("width", width) or 0),
                height=int(data.get("height", height) or 0),
            )
        except KeyError as exc:
            raise InputError(f"calibration lacks the field {exc.args[0]!r} (need fx, fy, cx, cy, baseline)",
                             code="bad_calibration") from None
        except (TypeError, ValueError) as exc:
            raise InputError(f"calibration has a non-numeric field: {exc}", code="bad_calibration") from None


def parse_image_size(text: str) -> tuple[int, int]:
    """``"HxW"`` (height x width, pixels, e.g. ``"256x512"``) -> ``(H, W)``; every tgvo option uses this order."""
    try:
        height, width = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise InputError(f"image size must be HxW (height x width in pixels, e.g. 256x512), got {text!r}",
                         code="bad_option") from None
    if height < 16 or width < 16:
        raise InputError(f"image size must be at least 16x16, got {text!r}", code="bad_option")
    return height, width
