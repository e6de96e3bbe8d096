"""Synthetic sequences rendered once into a cache folder and read back (benchmarks render the same drives often).

:func:`cached_synthetic_sequence` names the folder after its arguments, renders into a temporary sibling and
renames it when complete, so a half-written folder never counts. The frames are stored in the plain folder
layout (:mod:`model.data.folder`), losslessly, with the ground truth and calibration.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

from model.sequence import StereoSequence


def cached_synthetic_sequence(cache_dir: str | Path, preset: str, seed: int, frames: int,
                              size: tuple[int, int] | None = None, stops: str = "none", show_progress: bool = True,
                              workers: int = 1) -> StereoSequence:
    """A synthetic sequence rendered once into ``cache_dir`` and read back from there.

    Args:
        cache_dir: folder holding one sub-folder per rendered sequence.
        preset, seed, frames, stops: as for :func:`model.synthetic.make_sequence`.
        size: ``(H, W)`` pixels, or None for the preset's own size.
        show_progress: a progress bar while rendering.
        workers: render processes (the frames are the same for any count).

    Returns:
        A streaming :class:`~model.sequence.StereoSequence` with ground truth.
    """
    from tqdm import tqdm

    from model.data.folder import read_folder_sequence, write_folder_sequence
    from model.synthetic import make_sequence

    size_tag = "native" if size is None else f"{size[1]}x{size[0]}"
    stops_tag = "".join(ch if ch.isalnum() else "_" for ch in str(stops))
    folder = Path(cache_dir) / f"{preset}-seed{seed}-{size_tag}-n{frames}-stops_{stops_tag}"
    if not (folder / "times.txt").is_file():
        folder.parent.mkdir(parents=True, exist_ok=True)
        tmp = folder.with_name(folder.name + f".tmp{os.getpid()}")
        shutil.rmtree(tmp, ignore_errors=True)
        sequence = make_sequence(preset=preset, frames=frames, seed=seed, size=size, stops=stops, workers=workers)
        with tqdm(total=frames, desc=f"rendering {folder.name}", unit="pair", disable=not show_progress) as bar:
            write_folder_sequence(sequence, tmp, progress=lambda done, total: bar.update(done - bar.n))
        shutil.rmtree(folder, ignore_errors=True)
        os.replace(tmp, folder)
    return read_folder_sequence(folder)
