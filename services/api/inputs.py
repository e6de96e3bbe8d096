"""What a job may read: the accepted file kinds, their magic bytes, and ``input_uri`` under allowed roots.

Accepted inputs: an MCAP log (``.mcap``), an archive of a sequence folder (``.zip``, ``.tar``, ``.tar.gz``,
``.tgz``) and, for ``input_uri`` only, a folder (KITTI or plain layout) on shared storage. The API checks
the name and the first bytes, so a mislabelled file is a 422 at once rather than a failed job later; the
contents (archive safety, MCAP structure) are checked by the worker's readers.
"""

from __future__ import annotations

import os
import re
from pathlib import Path
from urllib.parse import unquote, urlparse

from services.api.errors import ApiError

SNIFF_BYTES = 512
_SAFE_NAME = re.compile(r"[^A-Za-z0-9._-]+")
MCAP_MAGIC = b"\x89MCAP0\r\n"


def input_kind(name: str) -> str | None:
    """``mcap``, ``zip``, ``tar``, ``tar.gz`` from a file name, or None when the extension is not accepted."""
    lower = name.lower()
    for suffix, kind in ((".mcap", "mcap"), (".zip", "zip"), (".tar.gz", "tar.gz"), (".tgz", "tar.gz"),
                         (".tar", "tar")):
        if lower.endswith(suffix):
            return kind
    return None


def safe_filename(name: str | None) -> str:
    """A file name safe to store: the last path component, odd characters replaced, at most 120 chars."""
    base = (name or "").replace("\\", "/").rsplit("/", 1)[-1].strip()
    base = _SAFE_NAME.sub("_", base).lstrip(".") or "upload"
    if len(base) > 120:
        kind = input_kind(base)
        suffix = "." + kind if kind else ""
        base = base[: 120 - len(suffix)] + suffix
    return base


def check_kind(name: str) -> str:
    """The kind of an input file name; 415 when its extension is not one we read."""
    kind = input_kind(name)
    if kind is None:
        raise ApiError(415, "unsupported_input",
                       f"file {name!r} is not an accepted input: use .mcap, .zip, .tar, .tar.gz or .tgz")
    return kind


def check_magic(name: str, kind: str, head: bytes) -> None:
    """422 unless the first bytes of ``name`` match its kind (MCAP magic, zip, gzip or ustar headers)."""
    if not head:
        raise ApiError(422, "empty_input", f"file {name!r} is empty")
    if kind == "mcap" and not head.startswith(MCAP_MAGIC):
        raise ApiError(422, "not_mcap", f"file {name!r} is not an MCAP log: it does not start with the MCAP magic")
    if kind == "zip" and not (head.startswith(b"PK\x03\x04") or head.startswith(b"PK\x05\x06")):
        raise ApiError(422, "not_an_archive", f"file {name!r} is not a zip archive")
    if kind == "tar.gz" and not head.startswith(b"\x1f\x8b"):
        raise ApiError(422, "not_an_archive", f"file {name!r} is not a gzip-compressed tar archive")
    if kind == "tar" and (len(head) < 262 or head[257:262] != b"ustar"):
        raise ApiError(422, "not_an_archive", f"file {name!r} is not a tar archive (no ustar header)")


def resolve_input_uri(uri: str, roots: list[Path]) -> Path:
    """The local path of ``input_uri`` (``file://`` URI or absolute path).

    403 unless it lies under one of ``roots`` (after resolving links, so ``..`` or a symlink cannot escape);
    422 when it is malformed, missing, or a file of a kind we do not read.
    """
    if "\x00" in uri:
        raise ApiError(422, "invalid_input_uri", "input_uri contains a NUL character")
    if "://" in uri:
        parsed = urlparse(uri)
        if parsed.scheme != "file":
            raise ApiError(422, "invalid_input_uri",
                           f"input_uri scheme {parsed.scheme!r} is not supported: use file:// or an absolute path")
        if parsed.netloc not in ("", "localhost"):
            raise ApiError(422, "invalid_input_uri", f"input_uri host {parsed.netloc!r} is not supported")
        raw = unquote(parsed.path)
    else:
        raw = uri
    if not raw.startswith("/"):
        raise ApiError(422, "invalid_input_uri", f"input_uri {uri!r} must be an absolute path or a file:// URI")
    try:
        real = Path(os.path.realpath(raw))
    except (OSError, ValueError) as exc:
        raise ApiError(422, "invalid_input_uri", f"input_uri {uri!r} cannot be resolved: {exc}") from None
    allowed = False
    for root in roots:
        root_real = Path(os.path.realpath(os.path.expanduser(str(root))))
        if real == root_real or root_real in real.parents:
            allowed = True
            break
    if not allowed:
        raise ApiError(403, "input_uri_forbidden",
                       f"input_uri {uri!r} is outside the allowed input roots of this service")
    if real.is_dir():
        return real
    if not real.is_file():
        raise ApiError(422, "input_not_found", f"input_uri {uri!r} does not exist")
    kind = check_kind(real.name)
    with open(real, "rb") as fh:
        check_magic(real.name, kind, fh.read(SNIFF_BYTES))
    return real
