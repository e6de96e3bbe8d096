"""Opening user input as a :class:`~model.sequence.StereoSequence`.

:func:`open_sequence` is the one entry point the CLI, the worker and the trainer use. It accepts

* an MCAP log (``.mcap`` or the MCAP magic bytes) -> :func:`model.data.mcap_reader.open_mcap`;
* an archive (.zip, .tar, .tar.gz/.tgz, .tar.bz2, .tar.xz, judged by content) -> safely extracted into
  ``work_dir`` (:mod:`model.data.archive`), then opened as the folder it contains;
* a folder in the KITTI odometry layout (:mod:`model.data.kitti`): it has ``sequences/`` or ``image_2/`` /
  ``image_0/``;
* a folder in the plain layout (:mod:`model.data.folder`): it has ``left/`` and ``right/``;
* a folder holding exactly one ``.mcap`` file.

The formats are described for users in ``docs/input-formats.md``.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path
from typing import Any

from model.camera import StereoCalibration
from model.errors import InputError
from model.sequence import StereoSequence, check_subsampling

MCAP_MAGIC = b"\x89MCAP0\r\n"

__all__ = ["open_sequence", "is_mcap"]


def is_mcap(path: Path) -> bool:
    """True for a ``.mcap`` file name or a file starting with the MCAP magic bytes."""
    if path.suffix.lower() == ".mcap":
        return True
    try:
        with open(path, "rb") as fh:
            return fh.read(len(MCAP_MAGIC)) == MCAP_MAGIC
    except OSError:
        return False


def open_sequence(path: str | os.PathLike, *, sequence_id: str | None = None,
                  calibration: StereoCalibration | None = None, stride: int = 1, max_frames: int | None = None,
                  work_dir: str | os.PathLike | None = None,
                  mcap_options: dict[str, Any] | None = None) -> StereoSequence:
    """Open ``path`` (MCAP log, archive, KITTI folder or plain folder) as a streaming sequence.

    Args:
        path: the input (see the module docstring for what is recognised).
        sequence_id: the KITTI sequence under a dataset root (``"00"``); ignored by other layouts.
        calibration: overrides the calibration found in the input (its image size must match).
        stride, max_frames: keep every ``stride``-th source frame, at most ``max_frames`` of them; frames keep
            their source indices (semantics of :func:`model.sequence.subsample_positions`).
        work_dir: where an archive is extracted (a fresh ``extract-*`` folder is made inside); required for
            archives. The caller owns it and removes it when the job is done.
        mcap_options: further keyword arguments of ``open_mcap`` (topics, time window, tolerances).

    Raises:
        InputError: the input is missing, of an unknown kind, or invalid (the message says where).
    """
    check_subsampling(stride, max_frames)
    path = Path(path)
    if not path.exists():
        raise InputError(f"{path}: input not found", code="not_found")
    common = dict(sequence_id=sequence_id, calibration=calibration, stride=stride, max_frames=max_frames,
                  mcap_options=mcap_options)
    if path.is_dir():
        return _open_folder(path, **common)
    if is_mcap(path):
        return _open_mcap(path, calibration=calibration, stride=stride, max_frames=max_frames,
                          mcap_options=mcap_options)
    from model.data.archive import archive_kind, extract_archive

    if archive_kind(path) is None:
        raise InputError(f"{path}: not a recognised input (expected an .mcap log, a .zip/.tar/.tar.gz archive, "
                         "or a folder in the KITTI or left/right layout)", code="unknown_layout")
    if work_dir is None:
        raise ValueError("open_sequence needs work_dir to extract an archive")
    Path(work_dir).mkdir(parents=True, exist_ok=True)
    dest = Path(tempfile.mkdtemp(prefix="extract-", dir=work_dir)).resolve()
    try:
        root = extract_archive(path, dest)
    except BaseException:
        dest.rmdir()  # extract_archive leaves it empty on failure
        raise
    try:
        return _open_folder(root, **common)
    except InputError as exc:
        # Name files as they are inside the archive, not by our extraction folder.
        message = str(exc).replace(f"{dest}{os.sep}", "").replace(str(dest), ".")
        raise InputError(f"{path.name}: {message}", code=exc.code) from None


def _open_mcap(path: Path, *, calibration: StereoCalibration | None, stride: int, max_frames: int | None,
               mcap_options: dict[str, Any] | None) -> StereoSequence:
    from model.data.mcap_reader import open_mcap

    return open_mcap(path, calibration=calibration, stride=stride, max_frames=max_frames, **(mcap_options or {}))


def _open_folder(root: Path, *, sequence_id: str | None, calibration: StereoCalibration | None, stride: int,
                 max_frames: int | None, mcap_options: dict[str, Any] | None) -> StereoSequence:
    kitti_markers = ("sequences", "image_2", "image_0")
    if any((root / name).is_dir() for name in kitti_markers):
        from model.data.kitti import read_kitti_sequence

        return read_kitti_sequence(root, sequence_id, calibration=calibration, stride=stride, max_frames=max_frames)
    if (root / "left").is_dir():
        from model.data.folder import read_folder_sequence

        return read_folder_sequence(root, calibration=calibration, stride=stride, max_frames=max_frames)
    logs = sorted(p for p in root.iterdir() if p.is_file() and p.suffix.lower() == ".mcap")
    if len(logs) == 1:
        return _open_mcap(logs[0], calibration=calibration, stride=stride, max_frames=max_frames,
                          mcap_options=mcap_options)
    found = sorted(p.name + ("/" if p.is_dir() else "") for p in root.iterdir() if not p.name.startswith("."))
    shown = ", ".join(found[:12]) + (", ..." if len(found) > 12 else "") if found else "nothing"
    raise InputError(
        f"{root}: no known sequence layout (looked for sequences/, image_2/ or image_0/ (KITTI), left/ + right/ "
        f"(folder layout), or one .mcap file; found {shown}"
        + (f"; {len(logs)} .mcap files, pass one of them" if len(logs) > 1 else "") + ")",
        code="unknown_layout")
