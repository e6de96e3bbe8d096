"""Stereo frames and sequences.

A :class:`StereoSequence` streams frames: it holds a factory that opens the source afresh on every
iteration, so a sequence of any length costs the memory of one frame (plus whatever the reader buffers).
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from itertools import islice
from typing import TYPE_CHECKING, Any

import numpy as np

from model.camera import StereoCalibration
from model.errors import InputError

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


# ------------------------------------------------------------------------------------------- subsampling


def check_subsampling(stride: int = 1, max_frames: int | None = None) -> None:
    """Raise :class:`~model.errors.InputError` unless ``stride >= 1`` and ``max_frames`` is None or ``>= 1``."""
    if isinstance(stride, bool) or not isinstance(stride, (int, np.integer)) or stride < 1:
        raise InputError(f"stride must be an integer >= 1, got {stride!r}", code="bad_parameter")
    if max_frames is not None and (isinstance(max_frames, bool) or not isinstance(max_frames, (int, np.integer))
                                   or max_frames < 1):
        raise InputError(f"max_frames must be an integer >= 1 or None, got {max_frames!r}", code="bad_parameter")


def subsample_positions(length: int, stride: int = 1, max_frames: int | None = None) -> range:
    """Positions ``0, stride, 2*stride, ...`` of a source of ``length`` frames, at most ``max_frames`` of them.

    This is the one definition of stride/max_frames: keep every ``stride``-th frame of the source starting
    with the first, then stop after ``max_frames`` kept frames. Readers with random access (KITTI, folders)
    use it to avoid decoding skipped frames; :func:`subsample_sequence` applies it to any stream.
    """
    check_subsampling(stride, max_frames)
    positions = range(0, max(int(length), 0), int(stride))
    return positions if max_frames is None else positions[: int(max_frames)]


def subsampled_length(length: int | None, stride: int = 1, max_frames: int | None = None) -> int | None:
    """Number of frames :func:`subsample_positions` keeps from ``length`` (None when the length is unknown)."""
    if length is None:
        check_subsampling(stride, max_frames)
        return None
    return len(subsample_positions(length, stride, max_frames))


def subsample_sequence(sequence: StereoSequence, stride: int = 1, max_frames: int | None = None) -> StereoSequence:
    """A lazy view of ``sequence`` keeping every ``stride``-th frame, at most ``max_frames`` frames.

    Frames keep their source ``index`` and timestamp. ``ground_truth`` is passed on whole (it is keyed by
    source frame index, so evaluation selects the frames it needs). ``info`` gains ``stride`` and
    ``max_frames``. Returns ``sequence`` itself when nothing is removed.
    """
    check_subsampling(stride, max_frames)
    if stride == 1 and max_frames is None:
        return sequence
    source = sequence.open_frames

    def open_frames() -> Iterator[StereoFrame]:
        stop = None if max_frames is None else (int(max_frames) - 1) * int(stride) + 1  # never reads past the last kept
        return islice(source(), 0, stop, int(stride))

    return StereoSequence(
        calibration=sequence.calibration,
        open_frames=open_frames,
        length=subsampled_length(sequence.length, stride, max_frames),
        ground_truth=sequence.ground_truth,
        name=sequence.name,
        info={**sequence.info, "stride": int(stride), "max_frames": None if max_frames is None else int(max_frames)},
    )
