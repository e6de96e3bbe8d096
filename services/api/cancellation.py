"""Cancelling a job: shared by ``POST /v1/jobs/{id}/cancel`` and ``POST /v1/batches/{id}/cancel``.

A queued job is marked cancelled at once (and revoked from the broker); a running one gets its cancel flag,
which the worker checks between frames. A finished job is left as it is.
"""

from __future__ import annotations

from services.api.state import ApiState
from services.store import JobRecord, utc_now


class JobFinished(Exception):
    """The job was already succeeded, failed or cancelled: there is nothing to cancel."""

    def __init__(self, status: str) -> None:
        super().__init__(status)
        self.status = status


def cancel(state: ApiState, job_id: str) -> JobRecord:
    """Cancel one job and return its record as the change left it.

    Raises:
        JobFinished: the job had already finished (the record is unchanged).
        KeyError: the job has no record (deleted, or never existed).
    """
    was_queued = False

    def change(record: JobRecord) -> None:
        nonlocal was_queued
        if record.terminal:
            raise JobFinished(record.status)
        record.cancel_requested = True
        if record.status == "queued":
            was_queued = True
            record.status = "cancelled"
            record.finished_at = utc_now()
            record.progress.stage = "cancelled"

    record = state.store.update(job_id, change)
    state.store.request_cancel(job_id)
    if was_queued:
        try:  # belt and braces: the worker also skips a cancelled record
            state.celery.control.revoke(job_id)
        except Exception:
            pass
    return record
