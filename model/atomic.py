"""Atomic file writes: write to a temporary sibling, fsync, then rename over the target.

A reader (or a redelivered job) never sees a half-written file: it sees the old content or the new one.
"""

from __future__ import annotations

import contextlib
import errno
import os
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path


def _make_temp_sibling(path: Path) -> tuple[int, str]:
    """A new temporary file next to ``path`` with the permissions a plain ``open()`` would give (umask)."""
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    umask = os.umask(0)
    os.umask(umask)
    os.fchmod(fd, 0o666 & ~umask)
    return fd, tmp


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """Replace ``path`` with ``data`` atomically (parent folders are created)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = _make_temp_sibling(path)
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    """Replace ``path`` with UTF-8 ``text`` atomically."""
    atomic_write_bytes(path, text.encode("utf-8"))


@contextlib.contextmanager
def atomic_output(path: str | os.PathLike) -> Iterator[Path]:
    """Give a temporary sibling path to write ``path`` through (for writers that want a file name).

    On normal exit the temporary file is fsynced and renamed over ``path``; on an exception it is removed
    and ``path`` is left as it was::

        with atomic_output(out_dir / "trajectory.mcap") as tmp:
            write_trajectory_mcap(tmp, trajectory)
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = _make_temp_sibling(path)
    os.close(fd)
    tmp = Path(tmp_name)
    try:
        yield tmp
        with open(tmp, "rb+") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def atomic_move(src: str | os.PathLike, dst: str | os.PathLike) -> None:
    """Move the finished file ``src`` to ``dst`` so that ``dst`` appears complete or not at all.

    A rename when both are on one filesystem; otherwise a streamed copy to a temporary sibling of ``dst``
    (never the whole file in memory), fsync, rename, then ``src`` is removed.
    """
    src, dst = Path(src), Path(dst)
    dst.parent.mkdir(parents=True, exist_ok=True)
    with open(src, "rb") as fh:
        os.fsync(fh.fileno())
    try:
        os.replace(src, dst)
        return
    except OSError as exc:
        if exc.errno != errno.EXDEV:
            raise
    with atomic_output(dst) as tmp, open(src, "rb") as fin, open(tmp, "wb") as fout:
        shutil.copyfileobj(fin, fout, length=1 << 20)
    src.unlink()
