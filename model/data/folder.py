"""Reader and writer for the plain stereo folder layout.

::

    ROOT/left/<name>.png|.jpg    left images, sorted by name (digit runs compared as numbers)
    ROOT/right/<name>.png|.jpg   right images with the same names, one to one
    ROOT/calibration.yaml        fx, fy, cx, cy (pixels), baseline (metres), optional width, height
        (or calibration.yml / calibration.json with the same fields)
    ROOT/times.txt               optional, one timestamp (s) per frame; absent -> index / 10 Hz
    ROOT/poses.txt               optional ground truth, KITTI format (line i = frame i, or 13 numbers)
    ROOT/poses.tum               optional ground truth, TUM format (also groundtruth.tum), matched to the
                                 frames by timestamp within :data:`TUM_MATCH_TOLERANCE_S`

Frame ``i`` is the ``i``-th name in sorted order. :func:`write_folder_sequence` writes this layout.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable
from pathlib import Path

import numpy as np

from model.atomic import atomic_write_text
from model.camera import StereoCalibration
from model.data.file_frames import (check_calibration_size, file_sequence, first_image_size, frame_timestamps,
                                    kitti_ground_truth, pair_images)
from model.errors import InputError
from model.sequence import StereoSequence
from model.trajectory import Trajectory, read_tum, write_kitti

CALIBRATION_FILES = ("calibration.yaml", "calibration.yml", "calibration.json")
GROUND_TRUTH_FILES = ("poses.txt", "poses.tum", "groundtruth.tum")
TUM_MATCH_TOLERANCE_S = 1e-3
"""A TUM ground-truth pose belongs to a frame when their timestamps differ by at most this (seconds)."""


def read_calibration_file(path: Path) -> dict:
    """The mapping in a calibration YAML or JSON file; InputError naming file and line when it does not parse."""
    import yaml

    try:
        text = path.read_text()
    except UnicodeDecodeError:
        raise InputError(f"{path}: not a text file", code="bad_calibration") from None
    try:
        if path.suffix.lower() == ".json":
            data = json.loads(text)
        else:
            data = yaml.safe_load(text)
    except json.JSONDecodeError as exc:
        raise InputError(f"{path}:{exc.lineno}: invalid JSON ({exc.msg})", code="bad_calibration") from None
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f":{mark.line + 1}" if mark is not None else ""
        problem = getattr(exc, "problem", None) or str(exc)
        raise InputError(f"{path}{where}: invalid YAML ({problem})", code="bad_calibration") from None
    if not isinstance(data, dict):
        raise InputError(f"{path}: expected a mapping with fx, fy, cx, cy, baseline", code="bad_calibration")
    return data


def _find_calibration(root: Path) -> Path | None:
    found = [root / name for name in CALIBRATION_FILES if (root / name).is_file()]
    if len(found) > 1:
        raise InputError(f"{root}: several calibration files ({', '.join(p.name for p in found)}); keep one",
                         code="bad_calibration")
    return found[0] if found else None


def _tum_ground_truth(path: Path, timestamps: np.ndarray) -> Trajectory:
    """TUM poses matched to frames: frame i gets the pose nearest ``timestamps[i]`` if within tolerance."""
    tum = read_tum(path)
    pos = np.clip(np.searchsorted(tum.timestamps_s, timestamps), 1, max(len(tum) - 1, 1))
    before = np.maximum(pos - 1, 0)
    after = np.minimum(pos, len(tum) - 1)
    nearest = np.where(np.abs(tum.timestamps_s[before] - timestamps) <= np.abs(tum.timestamps_s[after] - timestamps),
                       before, after)
    matched = np.abs(tum.timestamps_s[nearest] - timestamps) <= TUM_MATCH_TOLERANCE_S
    if not matched.any():
        raise InputError(
            f"{path}: no pose within {TUM_MATCH_TOLERANCE_S * 1e3:g} ms of any frame timestamp (frames span "
            f"{timestamps[0]:.3f}..{timestamps[-1]:.3f} s, poses {tum.timestamps_s[0]:.3f}.."
            f"{tum.timestamps_s[-1]:.3f} s; is times.txt present and on the same clock?)",
            code="ground_truth_mismatch")
    frames = np.flatnonzero(matched)
    return Trajectory(tum.T_world_cam[nearest[frames]], timestamps[frames], frames)


def read_folder_sequence(path: str | os.PathLike, *, calibration: StereoCalibration | None = None,
                         stride: int = 1, max_frames: int | None = None) -> StereoSequence:
    """Open the plain folder layout (module docstring) as a streaming :class:`StereoSequence`.

    Args:
        path: the folder holding ``left/`` and ``right/``.
        calibration: overrides the calibration file (which may then be missing); its size must match.
        stride, max_frames: keep every ``stride``-th frame, at most ``max_frames`` (source indices kept).

    Ground truth, when a poses file exists, is ``T_world_cam`` of the left camera keyed by frame index.
    """
    root = Path(path)
    if not root.is_dir():
        raise InputError(f"{root}: folder not found", code="not_found")
    for side in ("left", "right"):
        if not (root / side).is_dir():
            raise InputError(f"{root}: no {side}/ folder (the folder layout needs left/ and right/)",
                             code="unknown_layout")
    pairs = pair_images(root / "left", root / "right")
    timestamps, times_source = frame_timestamps(root / "times.txt", len(pairs))
    width, height = first_image_size(pairs)
    info: dict = {"format": "folder", "timestamps": times_source}
    if calibration is None:
        calib_file = _find_calibration(root)
        if calib_file is None:
            raise InputError(f"{root}: no calibration file (looked for {', '.join(CALIBRATION_FILES)}) and none given",
                             code="bad_calibration")
        try:
            calibration = StereoCalibration.from_dict(read_calibration_file(calib_file), width=width, height=height)
        except InputError as exc:
            raise InputError(f"{calib_file}: {exc}", code=exc.code) from None
        info["calibration"] = calib_file.name
    else:
        info["calibration"] = "given"
    check_calibration_size(calibration, width, height, str(pairs[0][0]))
    ground_truth = None
    gt_file = next((root / name for name in GROUND_TRUTH_FILES if (root / name).is_file()), None)
    if gt_file is not None:
        if gt_file.suffix == ".txt":
            ground_truth = kitti_ground_truth(gt_file, timestamps)
        else:
            ground_truth = _tum_ground_truth(gt_file, timestamps)
        info["ground_truth"] = gt_file.name
    return file_sequence(pairs, timestamps, calibration, ground_truth=ground_truth, name=root.name, info=info,
                         stride=stride, max_frames=max_frames)


def write_folder_sequence(sequence: StereoSequence, out_dir: str | os.PathLike,
                          progress: Callable[[int, int | None], None] | None = None) -> Path:
    """Write ``sequence`` in the folder layout under ``out_dir`` (created) and return ``out_dir``.

    Images are lossless PNG named ``000000.png, 000001.png, ...`` in stream order; the written frame ``i``
    is the ``i``-th frame streamed (source indices are renumbered, so a subsampled sequence reads back with
    indices ``0..N-1``). Writes ``calibration.json`` (fx, fy, cx, cy, baseline, width, height),
    ``times.txt`` and, when the sequence has ground truth, ``poses.txt`` (KITTI format, with frame indices
    when some written frames have no pose). The same frames give byte-identical files.
    ``progress(done, total)`` is called after every frame.
    """
    import cv2

    out = Path(out_dir)
    (out / "left").mkdir(parents=True, exist_ok=True)
    (out / "right").mkdir(parents=True, exist_ok=True)
    stamps: list[float] = []
    source_indices: list[int] = []
    for i, frame in enumerate(sequence):
        name = f"{i:06d}.png"
        for side, image in (("left", frame.left), ("right", frame.right)):
            ok, encoded = cv2.imencode(".png", np.ascontiguousarray(image[:, :, ::-1]))
            if not ok:
                raise RuntimeError(f"PNG encoding failed for frame {frame.index}")
            (out / side / name).write_bytes(encoded.tobytes())
        stamps.append(frame.timestamp_s)
        source_indices.append(frame.index)
        if progress is not None:
            progress(i + 1, sequence.length)
    c = sequence.calibration
    calib = {"fx": c.fx, "fy": c.fy, "cx": c.cx, "cy": c.cy, "baseline": c.baseline_m,
             "width": c.width, "height": c.height}
    atomic_write_text(out / "calibration.json", json.dumps(calib, indent=2) + "\n")
    atomic_write_text(out / "times.txt", "".join(f"{float(t)!r}\n" for t in stamps))
    gt = sequence.ground_truth
    if gt is not None and source_indices:
        position_of = {index: pos for pos, index in enumerate(source_indices)}
        keep = [k for k, index in enumerate(gt.frame_indices) if int(index) in position_of]
        if keep:
            positions = np.array([position_of[int(gt.frame_indices[k])] for k in keep])
            order = np.argsort(positions)
            keep_arr = np.array(keep)[order]
            write_kitti(Trajectory(gt.T_world_cam[keep_arr], gt.timestamps_s[keep_arr], positions[order]),
                        out / "poses.txt")
    return out
