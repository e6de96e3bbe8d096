"""Waiting on jobs and watching their records (test helper for the service tests)."""

from __future__ import annotations

import json
import threading
import time
from pathlib import Path

TERMINAL = ("succeeded", "failed", "cancelled")


def wait_job(client, job_id: str, statuses=TERMINAL, timeout: float = 90.0, poll: float = 0.02) -> dict:
    """Poll ``GET /v1/jobs/{id}`` until its status is one of ``statuses``; AssertionError on timeout."""
    deadline = time.monotonic() + timeout
    while True:
        response = client.get(f"/v1/jobs/{job_id}")
        assert response.status_code == 200, response.text
        job = response.json()
        if job["status"] in statuses:
            return job
        assert time.monotonic() < deadline, f"job {job_id} still {job['status']} ({job['progress']}) after {timeout} s"
        time.sleep(poll)


def wait_record(data_dir: Path, job_id: str, predicate, timeout: float = 90.0, poll: float = 0.005) -> dict:
    """Poll the job's durable record on disk until ``predicate(record_dict)``; returns that record."""
    path = Path(data_dir) / "jobs" / job_id / "job.json"
    deadline = time.monotonic() + timeout
    while True:
        try:
            record = json.loads(path.read_text())
        except (FileNotFoundError, ValueError):
            record = None
        if record is not None and predicate(record):
            return record
        assert time.monotonic() < deadline, f"record of {job_id} never matched: {record}"
        time.sleep(poll)


class RecordWatcher:
    """Records every distinct (status, stage, done) a job's disk record shows, polling every few ms."""

    def __init__(self, data_dir: Path, job_id: str) -> None:
        self.path = Path(data_dir) / "jobs" / job_id / "job.json"
        self.seen: list[tuple[str, str, int]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                record = json.loads(self.path.read_text())
            except (FileNotFoundError, ValueError):
                record = None
            if record is not None:
                state = (record["status"], record["progress"]["stage"], record["progress"]["done"])
                if not self.seen or self.seen[-1] != state:
                    self.seen.append(state)
                if record["status"] in TERMINAL:
                    return
            time.sleep(0.003)

    def __enter__(self) -> "RecordWatcher":
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join(timeout=5)

    def join(self, timeout: float = 90.0) -> list[tuple[str, str, int]]:
        self._thread.join(timeout)
        return self.seen
