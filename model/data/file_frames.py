"""Stereo frames stored as image files: listing, pairing, decoding, timestamps and streaming.

The KITTI and plain-folder readers differ only in where they find things; both end up with a list of
``(left_file, right_file)`` pairs, optional per-frame timestamps and a calibration, and build a streaming
:class:`~model.sequence.StereoSequence` with :func:`file_sequence`. Every problem with the user's files is an
:class:`~model.errors.InputError` naming the file (and line, for text files).
"""

from __future__ import annotations

import re
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from model.camera import StereoCalibration
from model.errors import InputError
from model.sequence import StereoFrame, StereoSequence, subsample_positions, to_rgb
from model.trajectory import Trajectory, read_kitti

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")
"""Image file extensions the readers pick up (case-insensitive)."""

DEFAULT_RATE_HZ = 10.0
"""Frame rate assumed when a sequence has no ``times.txt`` (KITTI's rate): ``timestamp = index / 10``."""


def natural_key(name: str) -> tuple:
    """Sort key comparing digit runs as numbers, so ``2.png`` sorts before ``10.png``."""
    return tuple((0, int(part), "") if part.isdigit() else (1, 0, part) for part in re.split(r"(\d+)", name) if part)


def list_images(folder: Path) -> list[Path]:
    """Image files directly inside ``folder`` (extensions :data:`IMAGE_SUFFIXES`), in natural name order.

    Hidden files (``.name``, e.g. macOS ``._`` resource forks) are ignored.
    """
    files = [p for p in folder.iterdir()
             if p.suffix.lower() in IMAGE_SUFFIXES and not p.name.startswith(".") and p.is_file()]
    return sorted(files, key=lambda p: natural_key(p.name))


def pair_images(left_dir: Path, right_dir: Path) -> list[tuple[Path, Path]]:
    """Pair the images of two folders one to one by file name; nothing is decoded.

    Raises InputError when a folder has no images, when the counts differ (both counts named) or when a
    name has no partner (the first unmatched name is reported).
    """
    left, right = list_images(left_dir), list_images(right_dir)
    if not left:
        raise InputError(f"{left_dir}: no images (looked for {', '.join(IMAGE_SUFFIXES)})", code="no_images")
    if not right:
        raise InputError(f"{right_dir}: no images (looked for {', '.join(IMAGE_SUFFIXES)})", code="no_images")
    right_names = {p.name for p in right}
    left_names = {p.name for p in left}
    unmatched = next((f"{left_dir / p.name} has no partner in {right_dir}" for p in left if p.name not in right_names),
                     None) or next((f"{right_dir / p.name} has no partner in {left_dir}" for p in right
                                    if p.name not in left_names), None)
    if len(left) != len(right):
        raise InputError(
            f"left/right image counts differ: {len(left)} in {left_dir}, {len(right)} in {right_dir}"
            + (f"; first unmatched: {unmatched}" if unmatched else ""),
            code="image_count_mismatch",
        )
    if unmatched:
        raise InputError(f"left/right image names do not match one to one: {unmatched}", code="image_name_mismatch")
    return list(zip(left, right))


def read_image(path: Path, gray: bool = False) -> np.ndarray:
    """Decode an image file to ``(H,W,3)`` uint8 RGB (gray replicated to 3 channels when ``gray``).

    EXIF orientation is ignored: camera frames are used as the sensor wrote them.
    """
    import cv2

    try:
        data = np.fromfile(path, dtype=np.uint8)
    except OSError as exc:
        raise InputError(f"{path}: cannot read image file ({exc.strerror or exc})", code="bad_image") from None
    image = None
    if data.size:
        flags = (cv2.IMREAD_GRAYSCALE if gray else cv2.IMREAD_COLOR) | cv2.IMREAD_IGNORE_ORIENTATION
        try:
            image = cv2.imdecode(data, flags)
        except cv2.error:
            image = None
    if image is None:
        raise InputError(f"{path}: not a readable image (corrupt, truncated or not PNG/JPEG)", code="bad_image")
    if gray:
        return to_rgb(image)
    return np.ascontiguousarray(image[:, :, ::-1])


def read_timestamps(path: Path, count: int) -> np.ndarray:
    """Read ``times.txt``: one timestamp in seconds per line, exactly ``count`` of them, increasing."""
    stamps: list[float] = []
    try:
        text = path.read_text()
    except UnicodeDecodeError:
        raise InputError(f"{path}: not a text file", code="bad_timestamps") from None
    for line_no, line in enumerate(text.splitlines(), start=1):
        stripped = line.split("#", 1)[0].strip()
        if not stripped:
            continue
        try:
            value = float(stripped)
        except ValueError:
            raise InputError(f"{path}:{line_no}: expected one timestamp in seconds, found {line.strip()!r}",
                             code="bad_timestamps") from None
        if not np.isfinite(value):
            raise InputError(f"{path}:{line_no}: timestamp is not finite", code="bad_timestamps")
        if stamps and value <= stamps[-1]:
            raise InputError(f"{path}:{line_no}: timestamp {value} does not increase", code="bad_timestamps")
        stamps.append(value)
    if len(stamps) != count:
        raise InputError(f"{path}: {len(stamps)} timestamps for {count} frames", code="timestamp_count_mismatch")
    return np.array(stamps, dtype=np.float64)


def frame_timestamps(times_file: Path, count: int) -> tuple[np.ndarray, str]:
    """Timestamps from ``times_file`` when it exists, else ``index / 10 Hz``; plus a note on the source."""
    if times_file.is_file():
        return read_timestamps(times_file, count), times_file.name
    return np.arange(count) / DEFAULT_RATE_HZ, f"none ({DEFAULT_RATE_HZ:g} Hz assumed)"


def kitti_ground_truth(poses_file: Path, timestamps: np.ndarray) -> Trajectory:
    """Read KITTI poses ``T_world_cam`` (camera -> world; line i = frame i, or 13 numbers keyed by index).

    The poses get the frames' timestamps; a pose for a frame the sequence does not have is an InputError.
    """
    gt = read_kitti(poses_file)
    if len(gt) and gt.frame_indices[-1] >= len(timestamps):
        raise InputError(
            f"{poses_file}: has a pose for frame {int(gt.frame_indices[-1])} but the sequence has "
            f"{len(timestamps)} frames", code="ground_truth_mismatch")
    return Trajectory(gt.T_world_cam, timestamps[gt.frame_indices], gt.frame_indices)


def check_calibration_size(calibration: StereoCalibration, width: int, height: int, source: str) -> None:
    """Raise InputError when ``calibration`` describes another image size than the images have."""
    if (calibration.width, calibration.height) != (width, height):
        raise InputError(
            f"calibration is for {calibration.width}x{calibration.height} images but {source} is "
            f"{width}x{height}", code="calibration_size_mismatch")


def file_sequence(pairs: Sequence[tuple[Path, Path]], timestamps: np.ndarray, calibration: StereoCalibration,
                  *, gray: bool = False, ground_truth: Trajectory | None = None, name: str = "",
                  info: dict[str, Any] | None = None, stride: int = 1,
                  max_frames: int | None = None) -> StereoSequence:
    """A streaming sequence over image pairs; frame ``i`` is ``pairs[i]`` at ``timestamps[i]``.

    Only the frames :func:`~model.sequence.subsample_positions` keeps are decoded, one pair at a time.
    Every frame must have the calibration's size; a different size or an unreadable file raises
    InputError naming the file when the iteration reaches it.
    """
    positions = subsample_positions(len(pairs), stride, max_frames)
    size = (calibration.height, calibration.width)

    def open_frames() -> Iterator[StereoFrame]:
        for position in positions:
            left_file, right_file = pairs[position]
            left = read_image(left_file, gray)
            right = read_image(right_file, gray)
            for file, image in ((left_file, left), (right_file, right)):
                if image.shape[:2] != size:
                    raise InputError(
                        f"{file}: image is {image.shape[1]}x{image.shape[0]} but the sequence's images are "
                        f"{size[1]}x{size[0]} (all images must have one size)", code="image_size_mismatch")
            yield StereoFrame(index=position, timestamp_s=float(timestamps[position]), left=left, right=right)

    info = dict(info or {})
    info.update(n_source_frames=len(pairs), stride=int(stride), max_frames=max_frames)
    return StereoSequence(calibration=calibration, open_frames=open_frames, length=len(positions),
                          ground_truth=ground_truth, name=name, info=info)


def first_image_size(pairs: Sequence[tuple[Path, Path]], gray: bool = False) -> tuple[int, int]:
    """``(width, height)`` of the first pair, which must agree between left and right."""
    left_file, right_file = pairs[0]
    left, right = read_image(left_file, gray), read_image(right_file, gray)
    if left.shape != right.shape:
        raise InputError(f"{left_file} is {left.shape[1]}x{left.shape[0]} but {right_file} is "
                         f"{right.shape[1]}x{right.shape[0]}", code="image_size_mismatch")
    return left.shape[1], left.shape[0]
