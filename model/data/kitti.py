"""Reader for the KITTI odometry layout.

::

    ROOT/sequences/NN/image_2/000000.png ...   left colour camera   (image_0: left gray)
    ROOT/sequences/NN/image_3/000000.png ...   right colour camera  (image_1: right gray)
    ROOT/sequences/NN/calib.txt                 "P0: 12 numbers" ... "P3: ...", "Tr: ..." (3x4, row-major)
    ROOT/sequences/NN/times.txt                 one timestamp (s) per frame; absent -> index / 10 Hz
    ROOT/poses/NN.txt                           optional ground truth, KITTI pose format

Calibration comes from the left and right projection matrices of the chosen pair (P2/P3 for colour,
P0/P1 for gray): focal length and principal point from the left one, baseline
``(P_left[0,3] - P_right[0,3]) / fx`` metres. KITTI's ground truth is the pose of camera 0 (left gray);
for the colour pair it is used as given, like the published benchmark tables do, and ``info`` records
where the colour camera sits relative to camera 0 (about 6 cm to its left on the real rig).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from model.camera import StereoCalibration
from model.data.file_frames import (check_calibration_size, file_sequence, first_image_size, frame_timestamps,
                                    kitti_ground_truth, pair_images)
from model.errors import InputError
from model.sequence import StereoSequence

COLOUR_FOLDERS = ("image_2", "image_3")
GRAY_FOLDERS = ("image_0", "image_1")


def read_kitti_calib(path: Path) -> dict[str, np.ndarray]:
    """Parse ``calib.txt`` into ``{"P0": (3,4), ..., "Tr": (3,4)}``; each line ``KEY: 12 numbers``.

    Raises InputError naming the line when it has no ``KEY:``, a non-number, or not 12 numbers.
    """
    try:
        text = path.read_text()
    except UnicodeDecodeError:
        raise InputError(f"{path}: not a text file", code="bad_calibration") from None
    matrices: dict[str, np.ndarray] = {}
    for line_no, line in enumerate(text.splitlines(), start=1):
        if not line.strip():
            continue
        key, sep, rest = line.partition(":")
        key = key.strip()
        if not sep or not key or " " in key:
            raise InputError(f"{path}:{line_no}: expected 'NAME: 12 numbers', found {line.strip()[:60]!r}",
                             code="bad_calibration")
        try:
            values = np.array([float(v) for v in rest.split()])
        except ValueError:
            raise InputError(f"{path}:{line_no}: non-numeric value in {key}", code="bad_calibration") from None
        if len(values) != 12 or not np.all(np.isfinite(values)):
            raise InputError(f"{path}:{line_no}: {key} needs 12 finite numbers (a 3x4 matrix), found {len(values)}",
                             code="bad_calibration")
        if key in matrices:
            raise InputError(f"{path}:{line_no}: {key} appears twice", code="bad_calibration")
        matrices[key] = values.reshape(3, 4)
    return matrices


def calibration_from_projections(P_left: np.ndarray, P_right: np.ndarray, width: int, height: int) -> StereoCalibration:
    """Rectified calibration from 3x4 projections: intrinsics of the left, baseline from both ``[0,3]`` terms.

    ``baseline_m = (P_left[0,3] - P_right[0,3]) / fx``, which stays right when the projections are given
    relative to another reference camera (the left ``P[0,3]`` is then not zero).
    """
    fx = float(P_left[0, 0])
    if fx <= 0:
        raise InputError(f"left projection has fx = {fx}, must be > 0", code="bad_calibration")
    return StereoCalibration(fx=fx, fy=float(P_left[1, 1]), cx=float(P_left[0, 2]), cy=float(P_left[1, 2]),
                             baseline_m=(float(P_left[0, 3]) - float(P_right[0, 3])) / fx,
                             width=int(width), height=int(height))


def _sequence_names(sequences_dir: Path) -> list[str]:
    return sorted(p.name for p in sequences_dir.iterdir() if p.is_dir() and not p.name.startswith("."))


def _same_id(a: str, b: str) -> bool:
    return a == b or (a.isdigit() and b.isdigit() and int(a) == int(b))


def find_kitti_sequence(path: Path, sequence_id: str | None = None) -> tuple[Path, Path]:
    """``(sequence folder, ground-truth poses file that may not exist)`` for a dataset root or a sequence folder.

    A root (has ``sequences/``) needs ``sequence_id`` unless it holds exactly one sequence; ids match
    numerically (``"3"`` finds ``03``). A sequence folder's poses are looked for in ``../../poses/NN.txt``.
    """
    if not path.is_dir():
        raise InputError(f"{path}: KITTI folder not found", code="not_found")
    sequences_dir = path / "sequences"
    if sequences_dir.is_dir():
        names = _sequence_names(sequences_dir)
        if not names:
            raise InputError(f"{sequences_dir}: no sequence folders", code="no_images")
        if sequence_id is None:
            if len(names) != 1:
                raise InputError(f"{path}: holds {len(names)} sequences ({', '.join(names[:20])}"
                                 f"{', ...' if len(names) > 20 else ''}); say which with sequence_id",
                                 code="sequence_id_required")
            name = names[0]
        else:
            matches = [n for n in names if _same_id(n, str(sequence_id))]
            if not matches:
                raise InputError(f"{sequences_dir}: no sequence {sequence_id!r} (found {', '.join(names[:20])})",
                                 code="not_found")
            name = matches[0]
        return sequences_dir / name, path / "poses" / f"{name}.txt"
    if any((path / folder).is_dir() for folder in COLOUR_FOLDERS + GRAY_FOLDERS):
        if sequence_id is not None and not _same_id(path.name, str(sequence_id)):
            raise InputError(f"{path}: is sequence {path.name!r}, but sequence {sequence_id!r} was asked for",
                             code="not_found")
        return path, path.parent.parent / "poses" / f"{path.name}.txt"
    raise InputError(f"{path}: not a KITTI odometry folder (looked for sequences/ or image_2/, image_0/)",
                     code="unknown_layout")


def _choose_pair(seq_dir: Path, color: bool) -> tuple[tuple[str, str], bool, str]:
    """``(folders, decode_as_gray, note)`` for the requested colour mode and the folders present."""
    has = {name: (seq_dir / name).is_dir() for name in COLOUR_FOLDERS + GRAY_FOLDERS}
    colour_ok = has["image_2"] and has["image_3"]
    gray_ok = has["image_0"] and has["image_1"]
    if color and colour_ok:
        return COLOUR_FOLDERS, False, "colour pair"
    if gray_ok:
        return GRAY_FOLDERS, True, "gray pair" if not color else "gray pair (no colour pair image_2 + image_3)"
    if colour_ok:
        return COLOUR_FOLDERS, True, "colour pair decoded as gray (no gray pair image_0 + image_1)"
    present = [name for name, ok in has.items() if ok]
    raise InputError(f"{seq_dir}: no complete stereo pair of image folders (need image_2 + image_3 or "
                     f"image_0 + image_1; found {', '.join(present) or 'none'})", code="no_images")


def read_kitti_sequence(path: str | os.PathLike, sequence_id: str | None = None, color: bool = True, *,
                        calibration: StereoCalibration | None = None, stride: int = 1,
                        max_frames: int | None = None) -> StereoSequence:
    """Open a KITTI odometry sequence as a streaming :class:`StereoSequence` (images decoded lazily).

    Args:
        path: the dataset root (with ``sequences/``) or one sequence folder.
        sequence_id: which sequence under a root (``"00"``; numeric match), optional with a single one.
        color: use the colour pair ``image_2/3`` when present (else the gray ``image_0/1``); False
            prefers the gray pair and decodes colour images as gray when it is absent.
        calibration: overrides ``calib.txt`` (then calib.txt may be missing); its size must match the images.
        stride, max_frames: keep every ``stride``-th frame, at most ``max_frames`` (source indices kept).

    Ground truth (``poses/NN.txt``) when present: ``T_world_cam`` of camera 0, stamped with ``times.txt``.
    """
    path = Path(path)
    seq_dir, poses_file = find_kitti_sequence(path, sequence_id)
    folders, gray, note = _choose_pair(seq_dir, color)
    pairs = pair_images(seq_dir / folders[0], seq_dir / folders[1])
    timestamps, times_source = frame_timestamps(seq_dir / "times.txt", len(pairs))
    width, height = first_image_size(pairs, gray)
    info: dict = {"format": "kitti", "sequence": seq_dir.name, "folders": list(folders), "pair": note,
                  "timestamps": times_source}
    calib_file = seq_dir / "calib.txt"
    if calibration is None:
        if not calib_file.is_file():
            raise InputError(f"{calib_file}: not found (and no calibration given)", code="bad_calibration")
        matrices = read_kitti_calib(calib_file)
        keys = ("P2", "P3") if folders == COLOUR_FOLDERS else ("P0", "P1")
        missing = [k for k in keys if k not in matrices]
        if missing:
            raise InputError(f"{calib_file}: lacks {' and '.join(missing)} for {folders[0]}/{folders[1]}",
                             code="bad_calibration")
        P_left, P_right = matrices[keys[0]], matrices[keys[1]]
        try:
            calibration = calibration_from_projections(P_left, P_right, width, height)
        except InputError as exc:
            raise InputError(f"{calib_file}: {exc}", code=exc.code) from None
        info["calibration"] = f"calib.txt {keys[0]}/{keys[1]}"
        if not np.allclose(P_left[:, :3], P_right[:, :3], rtol=1e-3, atol=1e-3):
            info["warnings"] = [f"{keys[0]} and {keys[1]} have different intrinsics: images may not be rectified"]
        if "P0" in matrices and keys[0] != "P0":
            t_left = np.linalg.solve(matrices[keys[0]][:, :3], matrices[keys[0]][:, 3])
            info["left_camera_centre_in_cam0_m"] = [round(float(v), 6) for v in -t_left]
    else:
        check_calibration_size(calibration, width, height, str(pairs[0][0]))
        info["calibration"] = "given"
    ground_truth = None
    if poses_file.is_file():
        ground_truth = kitti_ground_truth(poses_file, timestamps)
        info["ground_truth"] = str(poses_file)
    return file_sequence(pairs, timestamps, calibration, gray=gray, ground_truth=ground_truth,
                         name=f"kitti-{seq_dir.name}", info=info, stride=stride, max_frames=max_frames)
