"""Streaming multipart uploads straight to the data volume, under a byte limit.

Starlette's ``request.form()`` spools every file to ``$TMPDIR`` with no total limit before the handler
runs (NOTES.md). Here the body is fed chunk by chunk to python-multipart's push parser: file parts are
written to ``dest_dir`` as they arrive (hashed on the way), other fields are kept in memory up to a small
cap, and the request fails with 413 the moment the file bytes pass the limit. ``Content-Length`` is checked
before anything is read.
"""

from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass, field
from pathlib import Path

from python_multipart.exceptions import MultipartParseError
from python_multipart.multipart import MultipartParser, parse_options_header
from starlette.requests import ClientDisconnect, Request

from services.api.errors import ApiError
from services.api.inputs import SNIFF_BYTES, safe_filename

MULTIPART_OVERHEAD_BYTES = 64 * 1024
WRITE_BUFFER_BYTES = 1 << 20


@dataclass
class ReceivedFile:
    """One uploaded file, on disk."""

    field: str
    filename: str
    path: Path
    size: int = 0
    sha256: str = ""
    head: bytes = b""


@dataclass
class ReceivedForm:
    """A parsed multipart body: the files (in order) and the text fields."""

    files: list[ReceivedFile] = field(default_factory=list)
    fields: dict[str, str] = field(default_factory=dict)


def check_content_length(request: Request, limit: int) -> None:
    """413 when the declared body size exceeds ``limit``; 400 when the header is not a number."""
    declared = request.headers.get("content-length")
    if declared is None:
        return
    try:
        size = int(declared)
    except ValueError:
        raise ApiError(400, "bad_request", f"Content-Length {declared!r} is not a number") from None
    if size > limit:
        raise ApiError(413, "payload_too_large",
                       f"the request body ({size} bytes) exceeds this service's upload limit ({limit} bytes)")


class _Receiver:
    """python-multipart callbacks that route parts to files or fields, enforcing the limits."""

    def __init__(self, dest_dir: Path, file_fields: set[str], max_file_bytes: int, max_field_bytes: int,
                 max_files: int) -> None:
        self.dest_dir = dest_dir
        self.file_fields = file_fields
        self.max_file_bytes = max_file_bytes
        self.max_field_bytes = max_field_bytes
        self.max_files = max_files
        self.form = ReceivedForm()
        self.file_bytes = 0
        self.field_bytes = 0
        self.finished = False
        self._header_field = bytearray()
        self._header_value = bytearray()
        self._headers: dict[str, str] = {}
        self._current_file: ReceivedFile | None = None
        self._fh = None
        self._hash = None
        self._field_name: str | None = None
        self._field_data = bytearray()

    # header callbacks
    def on_part_begin(self) -> None:
        self._headers = {}

    def on_header_field(self, data: bytes, start: int, end: int) -> None:
        self._header_field += data[start:end]

    def on_header_value(self, data: bytes, start: int, end: int) -> None:
        self._header_value += data[start:end]

    def on_header_end(self) -> None:
        # kept as latin-1 text, i.e. the raw bytes; names and file names are decoded as UTF-8 below
        self._headers[self._header_field.decode("latin-1").strip().lower()] = self._header_value.decode(
            "latin-1").strip()
        self._header_field.clear()
        self._header_value.clear()

    def on_headers_finished(self) -> None:
        disposition, options = parse_options_header(self._headers.get("content-disposition", "").encode("latin-1"))
        if disposition != b"form-data" or b"name" not in options:
            raise ApiError(422, "invalid_request", "a multipart part lacks Content-Disposition: form-data; name=...")
        name = options[b"name"].decode("utf-8", "replace")
        filename = options.get(b"filename")
        if filename is not None and name in self.file_fields:
            if len(self.form.files) >= self.max_files:
                raise ApiError(422, "too_many_files", f"at most {self.max_files} file(s) per request")
            safe = safe_filename(filename.decode("utf-8", "replace"))
            path = self.dest_dir / f"{len(self.form.files):04d}-{safe}"
            self._current_file = ReceivedFile(field=name, filename=safe, path=path)
            self._fh = open(path, "wb", buffering=WRITE_BUFFER_BYTES)
            self._hash = hashlib.sha256()
        elif filename is not None:
            raise ApiError(422, "invalid_request", f"unexpected file in form field {name!r}")
        else:
            self._field_name = name
            self._field_data = bytearray()

    def on_part_data(self, data: bytes, start: int, end: int) -> None:
        chunk = data[start:end]
        if self._current_file is not None:
            self.file_bytes += len(chunk)
            if self.file_bytes > self.max_file_bytes:
                raise ApiError(413, "payload_too_large",
                               f"the upload exceeds this service's limit of {self.max_file_bytes} bytes")
            current = self._current_file
            if len(current.head) < SNIFF_BYTES:
                current.head += chunk[: SNIFF_BYTES - len(current.head)]
            self._fh.write(chunk)
            self._hash.update(chunk)
            current.size += len(chunk)
        else:
            self.field_bytes += len(chunk)
            if self.field_bytes > self.max_field_bytes:
                raise ApiError(413, "payload_too_large",
                               f"form fields exceed {self.max_field_bytes} bytes (params must be small JSON)")
            self._field_data += chunk

    def on_part_end(self) -> None:
        if self._current_file is not None:
            self._fh.close()
            self._fh = None
            self._current_file.sha256 = self._hash.hexdigest()
            self.form.files.append(self._current_file)
            self._current_file = None
        elif self._field_name is not None:
            try:
                value = self._field_data.decode("utf-8")
            except UnicodeDecodeError:
                raise ApiError(422, "invalid_request", f"form field {self._field_name!r} is not UTF-8 text") from None
            self.form.fields[self._field_name] = value
            self._field_name = None

    def on_end(self) -> None:
        self.finished = True

    def close(self) -> None:
        if self._fh is not None:
            self._fh.close()
            self._fh = None

    def callbacks(self) -> dict:
        return {name: getattr(self, name) for name in (
            "on_part_begin", "on_header_field", "on_header_value", "on_header_end", "on_headers_finished",
            "on_part_data", "on_part_end", "on_end")}


async def receive_multipart(request: Request, dest_dir: Path, *, file_fields: set[str], max_file_bytes: int,
                            max_field_bytes: int, max_files: int = 1) -> ReceivedForm:
    """Stream a ``multipart/form-data`` body into ``dest_dir`` (created); files in ``file_fields`` go to disk.

    Raises ApiError: 413 past the limits (the partial files are left for the caller to delete with
    ``dest_dir``), 400/422 for a malformed body.
    """
    content_type, options = parse_options_header(request.headers.get("content-type", ""))
    if content_type != b"multipart/form-data" or not options.get(b"boundary"):
        raise ApiError(415, "unsupported_media_type", "expected multipart/form-data with a boundary")
    check_content_length(request, max_file_bytes + max_field_bytes + MULTIPART_OVERHEAD_BYTES)
    dest_dir.mkdir(parents=True, exist_ok=True)
    receiver = _Receiver(dest_dir, file_fields, max_file_bytes, max_field_bytes, max_files)
    parser = MultipartParser(options[b"boundary"], receiver.callbacks())
    try:
        async for chunk in request.stream():
            if chunk:
                parser.write(chunk)
        parser.finalize()
    except MultipartParseError as exc:
        raise ApiError(400, "bad_request", f"malformed multipart body: {exc}") from None
    except ClientDisconnect:
        raise ApiError(400, "bad_request", "the client disconnected during the upload") from None
    finally:
        receiver.close()
    if not receiver.finished:
        raise ApiError(400, "bad_request", "the multipart body ended before its closing boundary")
    return receiver.form


def fsync_file(path: Path) -> None:
    """Flush an uploaded file to stable storage before the job that reads it is queued."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
