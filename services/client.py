"""A small HTTP client of the tgvo API (used by ``tgvo submit/status/fetch/demo`` and the service benchmark).

Uploads stream from disk (a folder is zipped first); downloads stream to disk. Errors of the API come back
as :class:`ServiceError` with the HTTP status, the error code and message.
"""

from __future__ import annotations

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
        path = Path(path)
        with tempfile.TemporaryDirectory(prefix="tgvo-upload-") as tmp:
            if path.is_dir():
                path = zip_folder(path, Path(tmp) / f"{path.name or 'sequence'}.zip")
            headers = {"Idempotency-Key": idempotency_key} if idempotency_key else {}
            with open(path, "rb") as fh:
                files = {"file": (path.name, _ProgressReader(fh, on_bytes), "application/octet-stream")}
                data = {"params": json.dumps(params or {})}
                response = self.http.post("/v1/jobs", files=files, data=data, headers=headers,
                                          timeout=httpx.Timeout(None, connect=10.0))
        return self._check(response).json()

    def submit_uri(self, uri: str, params: dict | None = None, *, idempotency_key: str | None = None) -> dict:
        """Submit data already on the service's shared storage; returns the job."""
        headers = {"Idempotency-Key": idempotency_key} if idempotency_key else {}
        response = self.http.post("/v1/jobs", json={"input_uri": uri, "params": params or {}}, headers=headers)
        return self._check(response).json()

    def submit_batch_uris(self, uris: list[str], params: dict | None = None) -> dict:
        """A batch of inputs on shared storage; returns the batch."""
        return self._check(self.http.post("/v1/batches", json={"input_uris": uris, "params": params or {}})).json()

    def job(self, job_id: str) -> dict:
        """The job's current record."""
        return self._check(self.http.get(f"/v1/jobs/{job_id}")).json()

    def batch(self, batch_id: str) -> dict:
        """The batch with counts and rows."""
        return self._check(self.http.get(f"/v1/batches/{batch_id}")).json()

    def batches(self, *, limit: int = 20, cursor: str | None = None) -> dict:
        """One page of this tenant's batches, newest first (``items``, ``total``, ``next_cursor``)."""
        query = {"limit": limit, **({"cursor": cursor} if cursor is not None else {})}
        return self._check(self.http.get("/v1/batches", params=query)).json()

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
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        while True:
            job = self.job(job_id)
            if on_update is not None:
                on_update(job)
            if job["status"] in TERMINAL_STATUSES:
                return job
            if deadline is not None and time.monotonic() > deadline:
                raise TimeoutError(f"job {job_id} still {job['status']} after {timeout_s:g} s")
            time.sleep(poll_s)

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
