"""Safe extraction of user archives (.zip, .tar, .tar.gz/.tgz, also .tar.bz2/.tar.xz).

An uploaded archive is hostile until proven otherwise. :func:`extract_archive` refuses, with an
:class:`~model.errors.InputError` naming the offending entry:

* entries that would land outside the target folder: absolute paths (``/x``, ``C:\\x``), ``..`` components;
* anything but regular files and folders: symbolic links, hard links, devices, FIFOs, sockets;
* duplicate names and names that are both a file and a folder;
* more than ``max_entries`` entries, an archive with no files;
* more than ``max_total_bytes`` of extracted data, and compression ratios above ``max_ratio`` per entry or
  for the whole archive (zip bombs). Ratios are only judged past :data:`RATIO_CHECK_MIN_BYTES` so that small,
  very compressible text files pass.

Zip entries are all checked from the central directory before the first byte is written. Tar streams are
read once, entry by entry, each entry checked before it is written. In both cases the bytes actually
written are counted as they are written, so a header that lies about sizes cannot push the output past
the limits. Files are created with ``O_EXCL | O_NOFOLLOW`` in a folder that was empty, and on any error
everything extracted so far is removed again: the target folder is left empty, nothing outside it is touched.
Entries under ``__MACOSX/`` (macOS resource forks) are skipped.
"""

from __future__ import annotations

import io
import lzma
import os
import re
import shutil
import stat
import tarfile
import zipfile
import zlib
from collections.abc import Callable, Collection
from pathlib import Path

from model.errors import InputError

DEFAULT_MAX_TOTAL_BYTES = 32 * 2**30
"""Default cap on the extracted size: 32 GiB (KITTI's 22 colour sequences are about 65 GB, one is at most ~5)."""
DEFAULT_MAX_RATIO = 100.0
"""Default cap on uncompressed/compressed size; image archives are near 1, bombs near 1000."""
DEFAULT_MAX_ENTRIES = 200_000
"""Default cap on the number of entries (KITTI sequence 08 with gray and colour pairs has ~16,000 images)."""
RATIO_CHECK_MIN_BYTES = 1 << 20
"""Compression ratios are judged once an entry (or the archive) has produced this many bytes."""
ARCHIVE_SUFFIXES = (".zip", ".tar", ".tar.gz", ".tgz", ".tar.bz2", ".tbz2", ".tar.xz", ".txz")
LAYOUT_FOLDERS = frozenset({"sequences", "poses", "left", "right", "image_0", "image_1", "image_2", "image_3"})
"""Folder names that belong to a sequence layout: :func:`descend_single_folders` stops above them."""
SKIPPED_PREFIXES = ("__MACOSX",)

_CHUNK = 1 << 20
_DRIVE = re.compile(r"^[A-Za-z]:")


def archive_kind(path: str | os.PathLike) -> str | None:
    """``"zip"`` or ``"tar"`` (possibly compressed) judged from the file's content, else None."""
    path = Path(path)
    if not path.is_file():
        return None
    if zipfile.is_zipfile(path):
        return "zip"
    try:
        if tarfile.is_tarfile(path):
            return "tar"
    except (OSError, EOFError, zlib.error, lzma.LZMAError):
        return None
    return None


def safe_parts(archive: Path, name: str) -> tuple[str, ...]:
    """The path components of entry ``name`` below the target folder; InputError if it could escape.

    Backslashes count as separators (Windows tools write them); empty and ``.`` components are dropped.
    """
    if "\x00" in name:
        raise _unsafe(archive, name, "contains a NUL byte")
    normal = name.replace("\\", "/")
    if normal.startswith("/") or _DRIVE.match(normal):
        raise _unsafe(archive, name, "is an absolute path")
    parts = tuple(p for p in normal.split("/") if p not in ("", "."))
    if ".." in parts:
        raise _unsafe(archive, name, "has a '..' component (it would be written outside the target folder)")
    return parts


def _unsafe(archive: Path, name: str, why: str) -> InputError:
    return InputError(f"{archive.name}: entry {name!r} {why}; refusing the archive", code="archive_unsafe_entry")


class _Extraction:
    """Bookkeeping of one extraction: limits, counters, names seen; writes files under ``dest``."""

    def __init__(self, archive: Path, dest: Path, max_total_bytes: int, max_ratio: float, max_entries: int) -> None:
        self.archive, self.dest = archive, dest
        self.max_total_bytes, self.max_ratio, self.max_entries = max_total_bytes, max_ratio, max_entries
        self.entries = 0
        self.files = 0
        self.declared_bytes = 0
        self.written_bytes = 0
        self.kinds: dict[tuple[str, ...], str] = {}  # parts -> "file" | "dir"

    def count_entry(self, name: str) -> None:
        self.entries += 1
        if self.entries > self.max_entries:
            raise InputError(f"{self.archive.name}: more than {self.max_entries} entries (entry {name!r} is "
                             f"number {self.entries})", code="archive_too_many_entries")

    def register(self, name: str, kind: str, declared_size: int = 0) -> tuple[str, ...] | None:
        """Check entry ``name`` of ``kind`` ("file"/"dir") and return its parts, or None to skip it."""
        parts = safe_parts(self.archive, name)
        if not parts or parts[0] in SKIPPED_PREFIXES:
            return None
        for depth in range(1, len(parts)):
            if self.kinds.get(parts[:depth]) == "file":
                raise _unsafe(self.archive, name, f"lies below {'/'.join(parts[:depth])!r}, which is a file")
        previous = self.kinds.get(parts)
        if previous == "dir" and kind == "dir":
            return parts
        if previous is not None:
            raise _unsafe(self.archive, name, "appears twice" if previous == kind else "is both a file and a folder")
        if kind == "dir":
            for depth in range(1, len(parts) + 1):
                self.kinds.setdefault(parts[:depth], "dir")
            return parts
        for depth in range(1, len(parts)):
            self.kinds.setdefault(parts[:depth], "dir")
        self.kinds[parts] = "file"
        self.files += 1
        self.declared_bytes += max(int(declared_size), 0)
        if self.declared_bytes > self.max_total_bytes:
            raise InputError(f"{self.archive.name}: entry {name!r} brings the extracted size to "
                             f"{self.declared_bytes} bytes, over the limit of {self.max_total_bytes}",
                             code="archive_too_large")
        return parts

    def check_ratio(self, name: str, produced: int, compressed: int, whole_archive: bool = False) -> None:
        if produced < RATIO_CHECK_MIN_BYTES:
            return
        ratio = produced / max(compressed, 1)
        if ratio > self.max_ratio:
            what = f"the archive (up to entry {name!r})" if whole_archive else f"entry {name!r}"
            raise InputError(f"{self.archive.name}: {what} expands {ratio:.0f}:1, over the limit of "
                             f"{self.max_ratio:g}:1 (a zip bomb?)", code="archive_bomb")

    def make_dirs(self, parts: tuple[str, ...]) -> Path:
        """Create ``dest/parts...`` folder by folder, never through a link; return it."""
        current = self.dest
        for part in parts:
            current = current / part
            try:
                os.mkdir(current, 0o755)
            except FileExistsError:
                if current.is_symlink() or not current.is_dir():
                    raise _unsafe(self.archive, "/".join(parts), "collides with an existing file") from None
        return current

    def write_file(self, name: str, parts: tuple[str, ...], read: Callable[[int], bytes],
                   compressed_so_far: Callable[[], int], entry_compressed: Callable[[int], int]) -> None:
        """Stream one file entry to disk, counting bytes as they are written and checking every limit.

        ``read(n)`` returns the next decompressed bytes (b"" at the end), ``compressed_so_far()`` the
        archive bytes consumed in total and ``entry_compressed(start)`` those consumed by this entry, where
        ``start`` is the value ``compressed_so_far()`` had when the entry began.
        """
        parent = self.make_dirs(parts[:-1])
        target = parent / parts[-1]
        flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_BINARY", 0)
        try:
            fd = os.open(target, flags, 0o644)
        except FileExistsError:
            raise _unsafe(self.archive, name, "collides with an existing file") from None
        start = compressed_so_far()
        produced = 0
        with os.fdopen(fd, "wb") as out:
            while True:
                chunk = read(_CHUNK)
                if not chunk:
                    break
                produced += len(chunk)
                self.written_bytes += len(chunk)
                if self.written_bytes > self.max_total_bytes:
                    raise InputError(f"{self.archive.name}: entry {name!r} expands past the limit of "
                                     f"{self.max_total_bytes} extracted bytes", code="archive_too_large")
                self.check_ratio(name, produced, entry_compressed(start))
                self.check_ratio(name, self.written_bytes, compressed_so_far(), whole_archive=True)
                out.write(chunk)


def extract_archive(archive_path: str | os.PathLike, dest_dir: str | os.PathLike, *,
                    max_total_bytes: int = DEFAULT_MAX_TOTAL_BYTES, max_ratio: float = DEFAULT_MAX_RATIO,
                    max_entries: int = DEFAULT_MAX_ENTRIES) -> Path:
    """Extract a zip or tar archive into ``dest_dir`` safely and return the sequence root inside it.

    ``dest_dir`` is created if needed and must be empty. The root returned is ``dest_dir`` itself or, when
    the archive wraps everything in single folders (``seq.zip -> seq/left, seq/right``), the innermost
    such folder (see :func:`descend_single_folders`). Raises InputError for unsafe or broken archives
    (see the module docstring); the folder is then left empty.
    """
    archive = Path(archive_path)
    if not archive.is_file():
        raise InputError(f"{archive}: archive not found", code="not_found")
    dest = Path(dest_dir)
    dest.mkdir(parents=True, exist_ok=True)
    dest = dest.resolve()
    if any(dest.iterdir()):
        raise ValueError(f"extraction folder {dest} is not empty")
    kind = archive_kind(archive)
    if kind is None:
        raise InputError(f"{archive.name}: not a zip or tar archive", code="archive_unknown_format")
    job = _Extraction(archive, dest, int(max_total_bytes), float(max_ratio), int(max_entries))
    try:
        if kind == "zip":
            _extract_zip(job)
        else:
            _extract_tar(job)
        if job.files == 0:
            raise InputError(f"{archive.name}: the archive contains no files", code="archive_empty")
    except BaseException:
        for child in list(dest.iterdir()):
            if child.is_dir() and not child.is_symlink():
                shutil.rmtree(child, ignore_errors=True)
            else:
                child.unlink(missing_ok=True)
        raise
    return descend_single_folders(dest)


def descend_single_folders(root: Path, stop_at: Collection[str] = LAYOUT_FOLDERS) -> Path:
    """Follow ``root`` down while it holds exactly one visible entry, a folder not named in ``stop_at``.

    Hidden entries (``.DS_Store``) and ``__MACOSX`` are ignored.
    """
    while True:
        children = [c for c in root.iterdir() if not c.name.startswith(".") and c.name not in SKIPPED_PREFIXES]
        if len(children) != 1 or not children[0].is_dir() or children[0].is_symlink() or children[0].name in stop_at:
            return root
        root = children[0]


def _extract_zip(job: _Extraction) -> None:
    archive = job.archive
    try:
        zf = zipfile.ZipFile(archive)
    except (zipfile.BadZipFile, OSError, EOFError) as exc:
        raise InputError(f"{archive.name}: not a valid zip archive ({exc})", code="archive_corrupt") from None
    with zf:
        plan: list[tuple[zipfile.ZipInfo, tuple[str, ...]]] = []
        for info in zf.infolist():  # everything is checked before anything is written
            name = info.filename
            job.count_entry(name)
            file_type = stat.S_IFMT(info.external_attr >> 16)  # 0 when the writer recorded no Unix type
            if file_type == stat.S_IFLNK:
                raise _unsafe(archive, name, "is a symbolic link")
            is_dir = info.is_dir() or file_type == stat.S_IFDIR
            if file_type not in (0, stat.S_IFREG, stat.S_IFDIR):
                raise _unsafe(archive, name, "is a device, FIFO or socket, not a regular file")
            if info.flag_bits & 0x1:
                raise InputError(f"{archive.name}: entry {name!r} is encrypted", code="archive_unsupported")
            parts = job.register(name, "dir" if is_dir else "file", 0 if is_dir else info.file_size)
            if parts is None or is_dir:
                continue
            job.check_ratio(name, info.file_size, info.compress_size)
            plan.append((info, parts))
        archive_size = archive.stat().st_size
        if plan:
            job.check_ratio(plan[-1][0].filename, job.declared_bytes, archive_size, whole_archive=True)
        for info, parts in plan:
            name = info.filename
            try:
                with zf.open(info) as src:
                    job.write_file(name, parts, src.read, lambda: archive_size,
                                   lambda _start, size=info.compress_size: size)
            except (zipfile.BadZipFile, zlib.error, EOFError, lzma.LZMAError, NotImplementedError,
                    RuntimeError) as exc:
                raise InputError(f"{archive.name}: entry {name!r} is corrupt or unsupported ({exc})",
                                 code="archive_corrupt") from None
        # Directory entries (possibly empty folders) are created after the files; harmless either way.
        for parts, kind in job.kinds.items():
            if kind == "dir":
                job.make_dirs(parts)


class _CountingReader(io.RawIOBase):
    """A read-only file wrapper counting the bytes read through it (the compressed bytes of a tar stream)."""

    def __init__(self, raw) -> None:
        self._raw = raw
        self.count = 0

    def readable(self) -> bool:
        return True

    def read(self, size: int = -1) -> bytes:
        data = self._raw.read(size)
        self.count += len(data)
        return data


_TAR_STREAM_ERRORS = (tarfile.TarError, EOFError, zlib.error, lzma.LZMAError, OSError)


def _extract_tar(job: _Extraction) -> None:
    archive = job.archive
    with open(archive, "rb") as raw:
        counter = _CountingReader(raw)
        try:
            tf = tarfile.open(fileobj=counter, mode="r|*")
        except _TAR_STREAM_ERRORS as exc:
            raise InputError(f"{archive.name}: not a valid tar archive ({exc})", code="archive_corrupt") from None
        with tf:
            last = None
            while True:
                try:
                    member = tf.next()
                except _TAR_STREAM_ERRORS as exc:
                    where = f"after entry {last!r}" if last else "at its start"
                    raise InputError(f"{archive.name}: corrupt {where} ({exc})", code="archive_corrupt") from None
                if member is None:
                    break
                name = last = member.name
                job.count_entry(name)
                if member.issym():
                    raise _unsafe(archive, name, f"is a symbolic link (to {member.linkname!r})")
                if member.islnk():
                    raise _unsafe(archive, name, f"is a hard link (to {member.linkname!r})")
                if member.ischr() or member.isblk():
                    raise _unsafe(archive, name, "is a device file")
                if member.isfifo():
                    raise _unsafe(archive, name, "is a FIFO")
                if member.isdir():
                    parts = job.register(name, "dir")
                    if parts is not None:
                        job.make_dirs(parts)
                    continue
                if not member.isreg():
                    raise _unsafe(archive, name, f"has an unsupported entry type {member.type!r}")
                parts = job.register(name, "file", member.size)
                if parts is None:
                    continue
                try:
                    src = tf.extractfile(member)
                    job.write_file(name, parts, src.read, lambda: counter.count, lambda start: counter.count - start)
                except _TAR_STREAM_ERRORS as exc:
                    if isinstance(exc, OSError) and not isinstance(exc, tarfile.TarError) and exc.errno is not None:
                        raise  # a real I/O error of ours (disk full, permissions), not the user's data
                    raise InputError(f"{archive.name}: entry {name!r} is corrupt or truncated ({exc})",
                                     code="archive_corrupt") from None
            _check_tar_tail(job, tf, counter, last)


def _check_tar_tail(job: _Extraction, tf: tarfile.TarFile, counter: _CountingReader, last: str | None) -> None:
    """After the end-of-archive marker only zero padding may follow; anything else means a header lied."""
    padding = 0
    while True:
        try:
            chunk = tf.fileobj.read(_CHUNK)
        except _TAR_STREAM_ERRORS as exc:
            raise InputError(f"{job.archive.name}: corrupt after entry {last!r} ({exc})",
                             code="archive_corrupt") from None
        if not chunk:
            return
        if chunk.strip(b"\0"):
            raise InputError(f"{job.archive.name}: data after the end-of-archive marker, after entry {last!r} "
                             "(a header that lies about its size?)", code="archive_corrupt")
        padding += len(chunk)
        job.check_ratio(last or "", job.written_bytes + padding, counter.count, whole_archive=True)
