"""A small HTTP client of the tgvo API (used by ``tgvo submit/status/fetch/demo`` and the service benchmark).

Uploads stream from disk (a folder is zipped first); downloads stream to disk. Errors of the API come back
as :class:`ServiceError` with the HTTP status, the error code and message.
"""

from __future__ import annotations

import contextlib
import json
import os
import tempfile
import time
import zipfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import httpx

from api_schemas.jobs import TERMINAL_STATUSES

DEFAULT_URL = "http://127.0.0.1:8000"


class ServiceError(Exception):
    """The API answered with an error (``status`` 4xx/5xx, ``code``, ``message``)."""

    def __init__(self, status: int, code: str, message: str) -> None:
        super().__init__(f"{message} (HTTP {status}, {code})")
        self.status = status
        self.code = code
        self.message = message


class _ProgressReader:
    """A file wrapper that reports bytes read (httpx streams multipart files by reading them)."""

    def __init__(self, fh: Any, on_read: Callable[[int], None] | None) -> None:
        self._fh = fh
        self._on_read = on_read

    def read(self, size: int = -1) -> bytes:
        data = self._fh.read(size)
        if data and self._on_read is not None:
            self._on_read(len(data))
        return data

    def __getattr__(self, name: str) -> Any:  # fileno, seek, tell, name ...
        return getattr(self._fh, name)


def zip_folder(folder: Path, archive: Path) -> Path:
    """Store ``folder`` in a zip under its own name (no compression: images are compressed already)."""
    folder = Path(folder)
    with zipfile.ZipFile(archive, "w", zipfile.ZIP_STORED, allowZip64=True) as zf:
        for path in sorted(folder.rglob("*")):
            if path.is_file() and not path.is_symlink():
                zf.write(path, Path(folder.name) / path.relative_to(folder))
    return archive


def _poll(fetch: Callable[[], dict], finished: Callable[[dict], bool], on_update: Callable[[dict], None] | None,
          poll_s: float, timeout_s: float | None, *, what: str) -> dict:
    """Call ``fetch`` every ``poll_s`` seconds until ``finished`` says so; returns the last answer."""
    deadline = None if timeout_s is None else time.monotonic() + timeout_s
    while True:
        answer = fetch()
        if on_update is not None:
            on_update(answer)
        if finished(answer):
            return answer
        if deadline is not None and time.monotonic() > deadline:
            raise TimeoutError(f"{what} unfinished after {timeout_s:g} s")
        time.sleep(poll_s)


def _idempotency_headers(key: str | None) -> dict[str, str]:
    """The ``Idempotency-Key`` header that makes a retried submit safe (none without a key)."""
    return {"Idempotency-Key": key} if key else {}


def _query(**params: object) -> dict[str, object]:
    """Query parameters with the unset (None) ones left out."""
    return {name: value for name, value in params.items() if value is not None}


class ServiceClient:
    """Talks to one tgvo API (``url``), optionally with a bearer ``token``."""

    def __init__(self, url: str | None = None, token: str | None = None, timeout: float = 60.0) -> None:
        self.url = (url or os.environ.get("TGVO_URL") or DEFAULT_URL).rstrip("/")
        token = token if token is not None else os.environ.get("TGVO_TOKEN")
        headers = {"Authorization": f"Bearer {token}"} if token else {}
        self.http = httpx.Client(base_url=self.url, headers=headers, timeout=httpx.Timeout(timeout, connect=10.0))

    def close(self) -> None:
        self.http.close()

    def __enter__(self) -> "ServiceClient":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    @staticmethod
    def _check(response: httpx.Response) -> httpx.Response:
        if response.status_code >= 400:
            try:
                error = response.json()["error"]
                code, message = error["code"], error["message"]
            except (ValueError, KeyError, TypeError):
                code, message = "error", response.text[:300]
            raise ServiceError(response.status_code, code, message)
        return response

    def healthy(self) -> bool:
        """True when ``/healthz`` answers 200."""
        try:
            return self.http.get("/healthz", timeout=3.0).status_code == 200
        except httpx.HTTPError:
            return False

    def submit_file(self, path: Path, params: dict | None = None, *, idempotency_key: str | None = None,
                    on_bytes: Callable[[int], None] | None = None) -> dict:
        """Upload a log or archive (a folder is zipped to a temporary file first); returns the job."""
        return self._upload("/v1/jobs", [Path(path)], params, idempotency_key, on_bytes)

    def submit_batch_files(self, paths: list[Path], params: dict | None = None, *,
                           idempotency_key: str | None = None,
                           on_bytes: Callable[[int], None] | None = None) -> dict:
        """Upload several logs or archives (folders zipped first) as one batch; returns the batch."""
        return self._upload("/v1/batches", [Path(p) for p in paths], params, idempotency_key, on_bytes)

    def _upload(self, route: str, paths: list[Path], params: dict | None, idempotency_key: str | None,
                on_bytes: Callable[[int], None] | None) -> dict:
        """POST ``paths`` as multipart ``file`` parts with ``params``, streamed from disk."""
        with tempfile.TemporaryDirectory(prefix="tgvo-upload-") as tmp, contextlib.ExitStack() as files_open:
            parts = []
            for index, path in enumerate(paths):
                if path.is_dir():  # a folder of its own per input: two folders may share a name
                    (Path(tmp) / str(index)).mkdir()
                    path = zip_folder(path, Path(tmp) / str(index) / f"{path.name or 'sequence'}.zip")
                fh = files_open.enter_context(open(path, "rb"))
                parts.append(("file", (path.name, _ProgressReader(fh, on_bytes), "application/octet-stream")))
            response = self.http.post(route, files=parts, data={"params": json.dumps(params or {})},
                                      headers=_idempotency_headers(idempotency_key),
                                      timeout=httpx.Timeout(None, connect=10.0))
        return self._check(response).json()

    def submit_uri(self, uri: str, params: dict | None = None, *, idempotency_key: str | None = None) -> dict:
        """Submit data already on the service's shared storage; returns the job."""
        response = self.http.post("/v1/jobs", json={"input_uri": uri, "params": params or {}},
                                  headers=_idempotency_headers(idempotency_key))
        return self._check(response).json()

    def submit_batch_uris(self, uris: list[str], params: dict | None = None, *,
                          idempotency_key: str | None = None) -> dict:
        """A batch of inputs on shared storage; returns the batch."""
        response = self.http.post("/v1/batches", json={"input_uris": uris, "params": params or {}},
                                  headers=_idempotency_headers(idempotency_key))
        return self._check(response).json()

    def job(self, job_id: str) -> dict:
        """The job's current record."""
        return self._check(self.http.get(f"/v1/jobs/{job_id}")).json()

    def batch(self, batch_id: str) -> dict:
        """The batch with counts and rows."""
        return self._check(self.http.get(f"/v1/batches/{batch_id}")).json()

    def jobs(self, *, status: str | None = None, batch_id: str | None = None, limit: int = 50,
             cursor: str | None = None) -> dict:
        """One page of this tenant's jobs, newest first (``items``, ``total``, ``next_cursor``)."""
        query = _query(status=status, batch_id=batch_id, limit=limit, cursor=cursor)
        return self._check(self.http.get("/v1/jobs", params=query)).json()

    def batches(self, *, limit: int = 20, cursor: str | None = None) -> dict:
        """One page of this tenant's batches, newest first (``items``, ``total``, ``next_cursor``)."""
        return self._check(self.http.get("/v1/batches", params=_query(limit=limit, cursor=cursor))).json()

    def cancel(self, job_id: str) -> dict:
        """Cancel a queued or running job."""
        return self._check(self.http.post(f"/v1/jobs/{job_id}/cancel")).json()

    def cancel_batch(self, batch_id: str) -> dict:
        """Cancel every queued or running job of a batch; returns the batch."""
        return self._check(self.http.post(f"/v1/batches/{batch_id}/cancel")).json()

    def delete(self, job_id: str) -> None:
        """Delete a finished job with its uploaded input and artifacts (409 while it is queued or running)."""
        self._check(self.http.delete(f"/v1/jobs/{job_id}"))

    def delete_batch(self, batch_id: str) -> None:
        """Delete a finished batch and all its jobs (409 while any of them is queued or running)."""
        self._check(self.http.delete(f"/v1/batches/{batch_id}"))

    def wait(self, job_id: str, *, on_update: Callable[[dict], None] | None = None, poll_s: float = 0.5,
             timeout_s: float | None = None) -> dict:
        """Poll until the job is succeeded, failed or cancelled; returns the final record."""
        return _poll(lambda: self.job(job_id), lambda job: job["status"] in TERMINAL_STATUSES,
                     on_update, poll_s, timeout_s, what=f"job {job_id}")

    def wait_batch(self, batch_id: str, *, on_update: Callable[[dict], None] | None = None, poll_s: float = 1.0,
                   timeout_s: float | None = None) -> dict:
        """Poll until every job of the batch has finished; returns the final batch."""
        return _poll(lambda: self.batch(batch_id), lambda batch: batch["finished"], on_update, poll_s, timeout_s,
                     what=f"batch {batch_id}")

    def download(self, job_id: str, name: str, target: Path) -> Path:
        """Stream one artifact to ``target`` (written to a temporary sibling, then renamed)."""
        target = Path(target)
        target.parent.mkdir(parents=True, exist_ok=True)
        tmp = target.with_name(f".{target.name}.part")
        with self.http.stream("GET", f"/v1/jobs/{job_id}/artifacts/{name}") as response:
            if response.status_code >= 400:
                response.read()
                self._check(response)
            with open(tmp, "wb") as fh:
                for chunk in response.iter_bytes(1 << 20):
                    fh.write(chunk)
        os.replace(tmp, target)
        return target

    def fetch_all(self, job_id: str, out_dir: Path) -> list[Path]:
        """Download every artifact of a finished job into ``out_dir``."""
        artifacts = self._check(self.http.get(f"/v1/jobs/{job_id}/artifacts")).json()
        return [self.download(job_id, a["name"], Path(out_dir) / a["name"]) for a in artifacts]
