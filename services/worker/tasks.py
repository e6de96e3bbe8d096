"""The one Celery task, ``tgvo.run_job(job_id)``: run a job's pipeline and keep its record true.

An attempt (one delivery of the task) goes:

1. read the record; a finished job (or a cancelled queued one) is left alone: redelivery is harmless;
2. take the job's lease in Redis (renewed by a thread while the attempt lives): a second delivery while a
   live attempt runs waits (retry after the lease period) instead of running the job twice;
3. mark it running (attempt id, start time, attempt count) and call
   :func:`services.worker.pipeline.run_pipeline` into a fresh staging folder ``runs/<attempt>/out``;
   progress goes into the record at most every ``progress_interval_s``; ``should_cancel`` is true when the
   owner cancelled (Redis flag), the time limit passed, or the lease was lost;
4. on success, point ``artifacts`` at the staging output (atomic symlink swap), then record success with
   the artifact list and summary; older attempts' folders are removed. A crash anywhere before the record
   says "succeeded" leaves the previous state, and the next delivery starts over in a new folder.

A fine-tuning job (``finetune.enabled``) runs with the service's bounds applied to its params
(:func:`job_run_params`: fine-tuning stops at ``settings.finetune_time_limit_s`` or the job's lower
``finetune.time_limit_s``; the job's own time limit still applies on top) and, once its pipeline has
succeeded, its ``finetuned.ckpt`` is registered as ``DATA_DIR/checkpoints/<tenant>/<name>.ckpt``
(:func:`register_finetuned`), the name being ``finetune.save_as`` or ``job-<job id>``. A cancelled or failed
job registers nothing.

Failures are recorded so the user can act: an :class:`~model.errors.InputError` keeps its message and
code; a time limit is ``time_limit_exceeded``; anything else is ``internal_error`` with the exception's type
and first line (the traceback goes to the worker log).
"""

from __future__ import annotations

import logging
import mimetypes
import os
import re
import secrets
import shutil
import socket
import threading
import time
from pathlib import Path
from typing import Any

import redis
from celery.exceptions import SoftTimeLimitExceeded

from api_schemas.jobs import Artifact, ErrorInfo, JobParams, JobProgress, JobSummary
from model.atomic import atomic_output
from model.errors import CancelledError, InputError
from services.settings import Settings
from services.store import JobRecord, JobStore, StoreBusyError, remove_tree, swap_symlink, utc_now
from services.worker import pipeline  # numpy, OpenCV: loaded once per worker, before the pool forks
from services.worker.celery_app import TASK_NAME, TgvoCelery

log = logging.getLogger(__name__)

CHECKPOINT_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,127}$")
MEDIA_TYPES = {
    ".txt": "text/plain", ".tum": "text/plain", ".json": "application/json", ".html": "text/html",
    ".png": "image/png", ".mcap": "application/x-mcap", ".npz": "application/octet-stream",
    ".npy": "application/octet-stream", ".csv": "text/csv",
}


def media_type_for(name: str) -> str:
    """The MIME type served for an artifact file name."""
    suffix = Path(name).suffix.lower()
    return MEDIA_TYPES.get(suffix) or mimetypes.guess_type(name)[0] or "application/octet-stream"


def list_artifacts(job_id: str, out_dir: Path) -> list[Artifact]:
    """Every finished file in ``out_dir`` (hidden temporaries skipped), sorted by name."""
    artifacts = []
    for path in sorted(out_dir.iterdir()):
        if path.name.startswith(".") or not path.is_file():
            continue
        artifacts.append(Artifact(name=path.name, size=path.stat().st_size, media_type=media_type_for(path.name),
                                  url=f"/v1/jobs/{job_id}/artifacts/{path.name}"))
    return artifacts


def make_checkpoint_resolver(settings: Settings, tenant: str):  # noqa: ANN201 - Callable[[str], Path]
    """``resolve_checkpoint(name) -> Path`` for one tenant.

    ``default`` is ``DATA_DIR/checkpoints/default.ckpt`` when the deployment put one there, else the
    packaged ``model/assets/default.ckpt``; any other name is ``DATA_DIR/checkpoints/<tenant>/<name>.ckpt``.
    Users never name file paths: a job cannot read another tenant's files through its checkpoint.
    """
    root = settings.resolved_data_dir / "checkpoints"

    def resolve(name: str) -> Path:
        if name == "default":
            candidates = [root / "default.ckpt", pipeline.DEFAULT_CHECKPOINT]
        else:
            candidates = [tenant_checkpoint_path(settings, tenant, name)]
        for path in candidates:
            if path.is_file():
                return path
        raise InputError(f"unknown checkpoint {name!r}: no such checkpoint for tenant {tenant!r}",
                         code="unknown_checkpoint")

    return resolve


def tenant_checkpoint_path(settings: Settings, tenant: str, name: str) -> Path:
    """Where the checkpoint ``name`` of ``tenant`` lives (what :func:`make_checkpoint_resolver` looks up)."""
    stem = name[:-5] if name.endswith(".ckpt") else name
    if not CHECKPOINT_NAME.match(stem) or ".." in stem:
        raise InputError(f"invalid checkpoint name {name!r}", code="unknown_checkpoint")
    return settings.resolved_data_dir / "checkpoints" / tenant / f"{stem}.ckpt"


def job_run_params(settings: Settings, record: JobRecord) -> JobParams:
    """The params the pipeline runs a job with: for fine-tuning, the effective time limit (the service's, or the
    job's when lower) and the name the adapted checkpoint is registered under (``save_as`` or ``job-<id>``)."""
    params = record.params
    if not params.finetune.enabled:
        return params
    limit = settings.finetune_time_limit_s
    if params.finetune.time_limit_s is not None:
        limit = min(limit, params.finetune.time_limit_s)
    finetune = params.finetune.model_copy(update={"time_limit_s": limit,
                                                  "save_as": params.finetune.save_as or f"job-{record.id}"})
    return params.model_copy(update={"finetune": finetune})


def register_finetuned(settings: Settings, tenant: str, name: str, out_dir: Path) -> Path:
    """Copy a succeeded attempt's ``finetuned.ckpt`` to the tenant's checkpoint ``name``, atomically (a job
    naming it sees the old file or the new one); a checkpoint of that name is replaced."""
    source = out_dir / pipeline.FINETUNED_ARTIFACT
    if not source.is_file():
        raise RuntimeError(f"fine-tuning succeeded but {source} is missing")
    target = tenant_checkpoint_path(settings, tenant, name)
    with atomic_output(target) as tmp:
        shutil.copyfile(source, tmp)
    return target


class _Attempt:
    """Live state of one attempt: lease renewal, throttled progress, cancel/time-limit checks."""

    def __init__(self, store: JobStore, record: JobRecord, attempt_id: str) -> None:
        self.store = store
        self.settings = store.settings
        self.job_id = record.id
        self.attempt_id = attempt_id
        limit = self.settings.job_time_limit_s
        if record.params.time_limit_s is not None:
            limit = min(limit, record.params.time_limit_s)
        self.time_limit_s = limit
        self.deadline = time.monotonic() + limit
        self.timed_out = False
        self.lease_lost = False
        self.cancelled = False
        self._last_cancel_check = 0.0
        self._last_progress = 0.0
        self._last_stage: str | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._renew, name=f"tgvo-lease-{record.id[:8]}", daemon=True)

    def __enter__(self) -> "_Attempt":
        self._thread.start()
        return self

    def __exit__(self, *exc: Any) -> None:
        self._stop.set()
        self._thread.join(timeout=5)
        try:
            self.store.release_lease(self.job_id, self.attempt_id)
        except Exception:
            log.warning("could not release the lease of job %s", self.job_id, exc_info=True)

    def _renew(self) -> None:
        period = max(self.settings.job_lease_s / 3.0, 0.05)
        while not self._stop.wait(period):
            try:
                if not self.store.renew_lease(self.job_id, self.attempt_id):
                    log.error("job %s attempt %s lost its lease; stopping", self.job_id, self.attempt_id)
                    self.lease_lost = True
                    return
            except Exception:
                log.warning("lease renewal of job %s failed (Redis away?)", self.job_id, exc_info=True)

    def should_cancel(self) -> bool:
        """True when the pipeline must stop: cancelled, past the time limit, or the lease was lost."""
        now = time.monotonic()
        if now > self.deadline:
            self.timed_out = True
            return True
        if self.lease_lost:
            return True
        if now - self._last_cancel_check >= self.settings.cancel_poll_s:
            self._last_cancel_check = now
            try:
                self.cancelled = self.store.cancel_flag(self.job_id)
            except Exception:
                log.warning("cancel check of job %s failed", self.job_id, exc_info=True)
        return self.cancelled

    def progress(self, stage: str, done: int, total: int | None) -> None:
        """Write (stage, done, total) into the record, at most every ``progress_interval_s``."""
        now = time.monotonic()
        finished_stage = total is not None and done >= total
        if stage == self._last_stage and not finished_stage and now - self._last_progress < self.settings.progress_interval_s:
            return
        self._last_stage, self._last_progress = stage, now
        value = JobProgress(stage=stage, done=max(int(done), 0), total=None if total is None else max(int(total), 0))

        def change(record: JobRecord) -> bool:
            if record.attempt_id != self.attempt_id or record.status != "running":
                return False
            record.progress = value
            return True

        try:
            self.store.update(self.job_id, change)
        except (StoreBusyError, KeyError):
            pass
        except Exception:
            log.warning("progress write of job %s failed", self.job_id, exc_info=True)


def run_job(store: JobStore, job_id: str, worker: str | None = None) -> str:
    """Run one attempt of a job. Returns the outcome: a final status, ``"skipped"`` or ``"lease_held"``."""
    settings = store.settings
    record = store.get(job_id)
    if record is None:
        log.error("job %s has no record; dropping its task", job_id)
        return "skipped"
    if record.terminal:
        log.info("job %s is already %s; nothing to do", job_id, record.status)
        return "skipped"
    if record.cancel_requested or store.cancel_flag(job_id):
        store.update(job_id, lambda r: _finish(r, "cancelled") if not r.terminal else False)
        return "cancelled"

    attempt_id = f"{int(time.time())}-{secrets.token_hex(4)}"
    if not store.acquire_lease(job_id, attempt_id):
        log.warning("job %s is held by a live attempt; retrying later", job_id)
        return "lease_held"

    def start(r: JobRecord) -> bool:
        if r.terminal:
            return False
        r.status = "running"
        r.attempt_id = attempt_id
        r.attempts += 1
        r.started_at = utc_now()
        r.worker = f"{worker or socket.gethostname()}/{os.getpid()}"
        r.progress = JobProgress(stage="starting", done=0, total=None)
        r.error = None
        return True

    with _Attempt(store, record, attempt_id) as attempt:
        record = store.update(job_id, start)
        if record.terminal or record.attempt_id != attempt_id:
            return "skipped"
        run_dir = store.job_dir(job_id) / "runs" / attempt_id
        out_dir, work_dir = run_dir / "out", run_dir / "work"
        out_dir.mkdir(parents=True, exist_ok=True)
        work_dir.mkdir(parents=True, exist_ok=True)
        try:
            params = job_run_params(settings, record)
            summary = pipeline.run_pipeline(
                Path(record.input_path), out_dir, params, work_dir=work_dir, progress=attempt.progress,
                should_cancel=attempt.should_cancel,
                resolve_checkpoint=make_checkpoint_resolver(settings, record.tenant))
            if not isinstance(summary, JobSummary):
                summary = JobSummary.model_validate(summary)
            if attempt.lease_lost:
                raise CancelledError("lease lost")
            if params.finetune.enabled:
                register_finetuned(settings, record.tenant, params.finetune.save_as, out_dir)
        except BaseException as exc:  # noqa: BLE001
            remove_tree(work_dir)
            if not isinstance(exc, Exception):
                # the worker is going down (SystemExit, KeyboardInterrupt): leave the job running; its lease
                # is released on the way out, so it is sent again and resumed by the next live worker
                raise
            if attempt.lease_lost:
                log.error("job %s attempt %s stopped: lease lost to another attempt", job_id, attempt_id)
                return "skipped"
            status, error = _failure(job_id, attempt_id, exc, attempt)
            # a finished job without success keeps no artifacts; clean up before the record says so
            remove_tree(store.artifacts_dir(job_id))
            store.delete_attempt_dirs(job_id)
            return _record_end(store, job_id, attempt_id, status, error=error)
        remove_tree(work_dir)
        artifacts = list_artifacts(job_id, out_dir)
        swap_symlink(store.artifacts_dir(job_id), out_dir)
        store.delete_attempt_dirs(job_id, keep=attempt_id)
        return _record_end(store, job_id, attempt_id, "succeeded", summary=summary, artifacts=artifacts)


def _failure(job_id: str, attempt_id: str, exc: Exception, attempt: _Attempt) -> tuple[str, ErrorInfo | None]:
    """The final status and error a failed attempt records."""
    if isinstance(exc, CancelledError):
        if attempt.timed_out:
            return "failed", ErrorInfo(code="time_limit",
                                       message=f"the job ran longer than its time limit of {attempt.time_limit_s:g} s")
        return "cancelled", None
    if isinstance(exc, SoftTimeLimitExceeded):
        return "failed", ErrorInfo(code="time_limit", message="the job ran longer than the worker's time limit")
    if isinstance(exc, InputError):
        return "failed", ErrorInfo(code=exc.code or "invalid_input", message=str(exc))
    log.error("job %s attempt %s failed", job_id, attempt_id, exc_info=exc)
    first_line = (str(exc).splitlines() or [""])[0][:200]
    return "failed", ErrorInfo(code="internal_error",
                               message=f"internal error ({type(exc).__name__}: {first_line}); job {job_id} in the worker log")


def _finish(record: JobRecord, status: str, error: ErrorInfo | None = None) -> bool:
    record.status = status  # type: ignore[assignment]
    record.finished_at = utc_now()
    record.error = error
    record.progress = JobProgress(stage="done" if status == "succeeded" else status,
                                  done=record.progress.done, total=record.progress.total)
    return True


def _record_end(store: JobStore, job_id: str, attempt_id: str, status: str, *, error: ErrorInfo | None = None,
                summary: JobSummary | None = None, artifacts: list[Artifact] | None = None) -> str:
    def change(r: JobRecord) -> bool:
        if r.terminal or r.attempt_id != attempt_id:
            return False
        _finish(r, status, error)
        if summary is not None:
            r.summary = summary
            r.progress = JobProgress(stage="done", done=summary.frames, total=summary.frames)
        if artifacts is not None:
            r.artifacts = artifacts
        return True

    for _ in range(5):
        try:
            record = store.update(job_id, change)
            return record.status if record.attempt_id == attempt_id else "skipped"
        except StoreBusyError:
            time.sleep(1.0)
    raise StoreBusyError(f"could not record the end of job {job_id}")


def register_tasks(app: TgvoCelery) -> None:
    """Register ``tgvo.run_job`` on ``app`` (uses ``app.tgvo_settings``)."""
    state: dict[str, JobStore] = {}

    @app.task(bind=True, name=TASK_NAME, acks_late=True, reject_on_worker_lost=True, max_retries=None,
              ignore_result=True)
    def run_job_task(self, job_id: str) -> str:  # noqa: ANN001
        if "store" not in state:
            state["store"] = JobStore(app.tgvo_settings)
        try:
            outcome = run_job(state["store"], job_id, worker=self.request.hostname)
        except (StoreBusyError, redis.exceptions.ConnectionError, redis.exceptions.TimeoutError) as exc:
            log.warning("job %s: the store is unavailable (%s); retrying", job_id, exc)
            raise self.retry(countdown=2.0, max_retries=None) from None
        if outcome == "lease_held":
            raise self.retry(countdown=app.tgvo_settings.job_lease_s, max_retries=None)
        return outcome
