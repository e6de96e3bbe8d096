"""Stereo frames and sequences.

A :class:`StereoSequence` streams frames: it holds a factory that opens the source afresh on every
iteration, so a sequence of any length costs the memory of one frame (plus whatever the reader buffers).
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from model.camera import StereoCalibration

if TYPE_CHECKING:
    from model.trajectory import Trajectory


@dataclass
class StereoFrame:
    """One rectified stereo pair.

    Attributes:
        index: frame number in the source sequence (0-based; gaps mean the source dropped frames).
        timestamp_s: capture time in seconds (source clock; header stamp for logs).
        left, right: images ``(H, W, 3)`` uint8 RGB (gray sources are replicated to 3 channels).
    """

    index: int
    timestamp_s: float
    left: np.ndarray
    right: np.ndarray

    def __post_init__(self) -> None:
        for name in ("left", "right"):
            img = getattr(self, name)
            if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
                raise ValueError(f"{name} image must be (H,W,3) uint8, got {img.shape} {img.dtype}")
        if self.left.shape != self.right.shape:
            raise ValueError(f"left {self.left.shape} and right {self.right.shape} images differ in size")


@dataclass
class StereoSequence:
    """A streaming stereo sequence.

    Attributes:
        calibration: the rectified rig (image size matches the frames).
        open_frames: zero-argument callable returning a fresh iterator of :class:`StereoFrame`.
        length: number of frames when known up front, else ``None``.
        ground_truth: optional ``Trajectory`` of the left camera's ``T_world_cam`` (by frame index).
        name: a human-readable name (folder or log name).
        info: reader diagnostics (topics chosen, dropped frames, ...), JSON-serialisable.
    """

    calibration: StereoCalibration
    open_frames: Callable[[], Iterator[StereoFrame]]
    length: int | None = None
    ground_truth: "Trajectory | None" = None
    name: str = ""
    info: dict[str, Any] = field(default_factory=dict)

    def __iter__(self) -> Iterator[StereoFrame]:
        return iter(self.open_frames())

    def __len__(self) -> int:
        if self.length is None:
            raise TypeError("this sequence's length is not known before reading it")
        return self.length


def to_rgb(image: np.ndarray) -> np.ndarray:
    """Gray ``(H,W)`` / ``(H,W,1)`` or RGB ``(H,W,3)`` / RGBA uint8 -> RGB ``(H,W,3)`` uint8."""
    if image.ndim == 2:
        image = image[:, :, None]
    if image.shape[2] == 1:
        return np.repeat(image, 3, axis=2)
    if image.shape[2] == 4:
        return np.ascontiguousarray(image[:, :, :3])
    return image
