"""The job store: one durable JSON record per job on disk, Redis for indexes and short-lived state.

Disk (``DATA_DIR``, shared by the API and every worker) is the source of truth::

    jobs/<id>/job.json             the record, rewritten atomically (model/atomic.py) under a per-job lock
    jobs/<id>/input/<file>         the uploaded input
    jobs/<id>/runs/<attempt>/      one staging folder per attempt: out/ (artifacts) and work/ (scratch)
    jobs/<id>/artifacts            symlink to the winning attempt's out/, swapped atomically
    batches/<id>.json              batch records
    trash/<id>.<token>/            a deleted job's folder, moved out of jobs/ in one rename, then removed

Redis holds what can be rebuilt from disk: sorted-set indexes of job ids by tenant, status and batch, and
of batch ids by tenant (scored by creation time), completed idempotency keys and the metric counters. When Redis lost them (a
flush, a restart without AOF) the marker key is gone and :meth:`JobStore.ensure_indexes` rebuilds everything
from the records, and sends the queued jobs' tasks again. Cancel flags, attempt leases and worker
heartbeats are live state only.

Deleting a finished job (:meth:`JobStore.delete`) renames its folder into ``trash/`` under the job's lock, so
from that moment the job does not exist for any reader; its index entries and its batch membership are
dropped after, and the folder removed last. A process killed in between leaves the folder in ``trash/``,
and the next deletion or index rebuild finishes the work (:meth:`JobStore.finish_deletions`).

Records are read from disk (never from a cache), so a restarted API, worker or Redis sees the same job.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import re
import secrets
import shutil
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import redis
from pydantic import BaseModel, Field

from api_schemas.jobs import JOB_STATUSES, TERMINAL_STATUSES, Job, JobParams
from model.atomic import atomic_write_text
from services.settings import Settings

log = logging.getLogger(__name__)

ID_PATTERN = re.compile(r"^[0-9a-f]{32}$")
PREFIX = "tgvo:"
INDEX_MARKER = PREFIX + "indexes:v2"  # v2: batches are indexed too
DURATION_BUCKETS_S: tuple[float, ...] = (1, 5, 10, 30, 60, 300, 900, 1800, 3600, 10800, 21600)
IDEMPOTENCY_IN_FLIGHT_TTL_S = 3600


def utc_now() -> datetime:
    """The current time, timezone-aware UTC."""
    return datetime.now(timezone.utc)


def new_id() -> str:
    """A fresh job/batch id: 32 lowercase hex digits."""
    return secrets.token_hex(16)


def is_valid_id(value: str) -> bool:
    """True when ``value`` looks like an id made by :func:`new_id` (anything else is simply not found)."""
    return bool(ID_PATTERN.match(value or ""))


class StoreBusyError(RuntimeError):
    """A per-job lock could not be taken in time (another process holds it)."""


class JobActiveError(RuntimeError):
    """The job is still queued or running, so it cannot be deleted (cancel it first)."""

    def __init__(self, job_id: str, status: str) -> None:
        super().__init__(f"job {job_id} is {status}")
        self.job_id = job_id
        self.status = status


class JobRecord(Job):
    """The durable record: the public :class:`Job` plus what only the service needs."""

    input_path: str = Field(description="absolute path the worker reads (upload or resolved input_uri)")
    idempotency_key: str | None = Field(None, description="hash of the client's Idempotency-Key")
    fingerprint: str | None = Field(None, description="hash of the request that created the job")
    attempt_id: str | None = Field(None, description="the attempt that last started running")
    worker: str | None = Field(None, description="worker name and process id of the latest attempt")

    def public(self) -> Job:
        """The API's view of this record."""
        return Job.model_validate(self.model_dump(include=set(Job.model_fields)))

    @property
    def terminal(self) -> bool:
        """True once the job succeeded, failed or was cancelled (a final state)."""
        return self.status in TERMINAL_STATUSES


class BatchRecord(BaseModel):
    """The durable record of a batch (its jobs carry ``batch_id``)."""

    id: str
    tenant: str
    created_at: datetime
    params: JobParams
    job_ids: list[str]
    idempotency_key: str | None = None
    fingerprint: str | None = None


@dataclass(frozen=True)
class IdempotencyState:
    """What an Idempotency-Key already stands for: a request in flight, or a finished one."""

    state: str  # "in_flight" | "done"
    kind: str | None = None  # "job" | "batch"
    id: str | None = None
    fingerprint: str | None = None


def hash_idempotency_key(key: str) -> str:
    """A fixed-length digest of a client's Idempotency-Key (keys are stored hashed)."""
    return hashlib.sha256(key.encode("utf-8")).hexdigest()[:40]


class JobStore:
    """Durable job and batch records plus their Redis indexes; safe to use from many processes."""

    def __init__(self, settings: Settings, client: redis.Redis | None = None,
                 requeue: Callable[[str], None] | None = None) -> None:
        """``requeue(job_id)`` sends a job's task again; a rebuild calls it for every queued job, because a
        Redis that lost the indexes has most likely lost the broker queue too (a duplicate is harmless)."""
        self.settings = settings
        self.requeue = requeue
        self.data_dir = settings.resolved_data_dir
        self.redis = client if client is not None else redis.Redis.from_url(
            settings.redis_url, socket_timeout=10, socket_connect_timeout=5, health_check_interval=30)

    # ------------------------------------------------------------------------------------------ paths

    def job_dir(self, job_id: str) -> Path:
        """``DATA_DIR/jobs/<id>``."""
        return self.data_dir / "jobs" / job_id

    def record_path(self, job_id: str) -> Path:
        """``DATA_DIR/jobs/<id>/job.json``."""
        return self.job_dir(job_id) / "job.json"

    def artifacts_dir(self, job_id: str) -> Path:
        """The job's artifacts folder (a symlink to the winning attempt's output)."""
        return self.job_dir(job_id) / "artifacts"

    def batch_path(self, batch_id: str) -> Path:
        """``DATA_DIR/batches/<id>.json``."""
        return self.data_dir / "batches" / f"{batch_id}.json"

    def trash_dir(self) -> Path:
        """Where deleted jobs' folders wait to be removed (same file system as the jobs)."""
        return self.data_dir / "trash"

    def uploads_dir(self) -> Path:
        """Where uploads stream to before they belong to a job (same file system as the jobs)."""
        return self.data_dir / "uploads"

    # ------------------------------------------------------------------------------------------ records

    def _write(self, record: JobRecord) -> None:
        atomic_write_text(self.record_path(record.id), record.model_dump_json(indent=1))

    def _read(self, job_id: str) -> JobRecord | None:
        return self._read_file(self.record_path(job_id))

    @staticmethod
    def _read_file(path: Path) -> JobRecord | None:
        try:
            text = path.read_text(encoding="utf-8")
        except FileNotFoundError:
            return None
        return JobRecord.model_validate_json(text)

    def get(self, job_id: str) -> JobRecord | None:
        """The job's record, or None when there is no such job."""
        if not is_valid_id(job_id):
            return None
        return self._read(job_id)

    def get_for_tenant(self, job_id: str, tenant: str | None) -> JobRecord | None:
        """The job's record when it exists and belongs to ``tenant`` (None: any tenant), else None."""
        record = self.get(job_id)
        if record is None or (tenant is not None and record.tenant != tenant):
            return None
        return record

    def create(self, record: JobRecord) -> None:
        """Store a new job record and index it."""
        self.ensure_indexes()
        self.job_dir(record.id).mkdir(parents=True, exist_ok=True)
        self._write(record)
        self._index(record, previous_status=None)

    def _lock(self, name: str) -> Any:
        """A Redis lock taken within 10 s (StoreBusyError otherwise). A record update takes milliseconds; the
        lock expires after 5 s, so a process killed while holding it (kill -9 mid-write) blocks it only briefly."""
        lock = self.redis.lock(f"{PREFIX}lock:{name}", timeout=5, blocking_timeout=10)
        if not lock.acquire():
            raise StoreBusyError(f"{name.replace(':', ' ')} is locked by another process")
        return lock

    @staticmethod
    def _release(lock: Any) -> None:
        try:
            lock.release()
        except redis.exceptions.LockError:
            log.warning("lock %s expired before release", lock.name)

    def update(self, job_id: str, change: Callable[[JobRecord], bool | None]) -> JobRecord:
        """Read-modify-write a record under its lock.

        ``change(record)`` edits the record in place; returning ``False`` means "nothing to write". Returns
        the record as stored afterwards. Raises KeyError for an unknown job, StoreBusyError when the lock
        cannot be taken within 10 s.
        """
        lock = self._lock(f"job:{job_id}")
        try:
            record = self._read(job_id)
            if record is None:
                raise KeyError(job_id)
            before = record.status
            was_terminal = record.terminal
            if change(record) is False:
                return record
            self._write(record)
            self._index(record, previous_status=before)
            if record.terminal and not was_terminal:
                self._count_finished(record, self.redis)
            return record
        finally:
            self._release(lock)

    def delete(self, job_id: str) -> JobRecord:
        """Delete a finished job: its record, its uploaded input and its artifacts; returns the record it had.

        An ``input_uri`` job's input lives outside the store and is left alone, and so is a checkpoint the job
        registered for its tenant (a copy). Raises KeyError for an unknown job, :class:`JobActiveError` while
        it is queued or running, StoreBusyError when its lock cannot be taken.
        """
        lock = self._lock(f"job:{job_id}")
        try:
            record = self._read(job_id) if is_valid_id(job_id) else None
            if record is None:
                raise KeyError(job_id)
            if not record.terminal:
                raise JobActiveError(job_id, record.status)
            self.trash_dir().mkdir(parents=True, exist_ok=True)
            os.replace(self.job_dir(job_id), self.trash_dir() / f"{job_id}.{secrets.token_hex(4)}")
        finally:
            self._release(lock)
        self.finish_deletions()
        return record

    def delete_batch(self, batch_id: str) -> None:
        """Delete a batch whose jobs have all finished, with every job (as :meth:`delete`).

        Raises KeyError for an unknown batch and :class:`JobActiveError` (naming the first job still queued
        or running) before anything is deleted.
        """
        batch = self.get_batch(batch_id)
        if batch is None:
            raise KeyError(batch_id)
        for job_id in batch.job_ids:
            record = self.get(job_id)
            if record is not None and not record.terminal:
                raise JobActiveError(job_id, record.status)
        for job_id in batch.job_ids:
            try:
                self.delete(job_id)
            except KeyError:  # gone already
                pass
        self._remove_batch(batch)  # also when its jobs were removed by hand

    def finish_deletions(self) -> int:
        """Complete every deletion in ``trash/``: drop the job from the indexes and from its batch, then remove
        the folder. Returns how many were finished (more than one only after a process died mid-deletion)."""
        trash = self.trash_dir()
        entries = sorted(trash.iterdir()) if trash.is_dir() else []
        for entry in entries:
            job_id = entry.name.split(".")[0]
            try:
                record = self._read_file(entry / "job.json")
            except (OSError, ValueError):
                record = None
            # every status index (a stale entry may sit in another one), and the record's own indexes
            keys = [f"{PREFIX}idx:status:{s}" for s in JOB_STATUSES]
            keys += self._index_keys(record) if record is not None else [PREFIX + "idx:all"]
            pipe = self.redis.pipeline()
            for key in keys:
                pipe.zrem(key, job_id)
            pipe.execute()
            if record is not None and record.batch_id:
                self._forget_batch_job(record.batch_id, job_id)
            remove_tree(entry)
        return len(entries)

    def _forget_batch_job(self, batch_id: str, job_id: str) -> None:
        """Drop a deleted job from its batch; the batch record goes with its last job."""
        lock = self._lock(f"batch:{batch_id}")
        try:
            batch = self.get_batch(batch_id)
            if batch is None or job_id not in batch.job_ids:
                return
            batch.job_ids = [i for i in batch.job_ids if i != job_id]
            if batch.job_ids:
                self._write_batch(batch)
            else:
                self._remove_batch(batch)
        finally:
            self._release(lock)

    def delete_attempt_dirs(self, job_id: str, keep: str | None = None) -> None:
        """Remove every attempt's staging folder except ``keep`` (the one the artifacts link points to)."""
        runs = self.job_dir(job_id) / "runs"
        if not runs.is_dir():
            return
        for entry in runs.iterdir():
            if entry.name != keep:
                shutil.rmtree(entry, ignore_errors=True)

    # ------------------------------------------------------------------------------------------ indexes

    @staticmethod
    def _index_keys(record: JobRecord) -> list[str]:
        keys = [PREFIX + "idx:all", f"{PREFIX}idx:tenant:{record.tenant}"]
        if record.batch_id:
            keys.append(f"{PREFIX}idx:batch:{record.batch_id}")
        return keys

    def _index(self, record: JobRecord, previous_status: str | None, pipe: Any = None) -> None:
        score = record.created_at.timestamp()
        own = pipe if pipe is not None else self.redis.pipeline()
        for key in self._index_keys(record):
            own.zadd(key, {record.id: score})
        if previous_status is not None and previous_status != record.status:
            own.zrem(f"{PREFIX}idx:status:{previous_status}", record.id)
        own.zadd(f"{PREFIX}idx:status:{record.status}", {record.id: score})
        if record.idempotency_key and record.fingerprint:
            age = (utc_now() - record.created_at).total_seconds()
            ttl = int(self.settings.idempotency_ttl_s - age)
            if ttl > 0 and previous_status is None:
                own.set(self._idem_key(record.tenant, record.idempotency_key), json.dumps(
                    {"state": "done", "kind": "job", "id": record.id, "fingerprint": record.fingerprint}), ex=ttl)
        if pipe is None:
            own.execute()

    def _iter_records(self) -> Iterable[JobRecord]:
        jobs = self.data_dir / "jobs"
        if not jobs.is_dir():
            return
        for entry in jobs.iterdir():
            if not is_valid_id(entry.name):
                continue
            try:
                record = self._read(entry.name)
            except ValueError:
                log.exception("unreadable job record %s", entry)
                continue
            if record is not None:
                yield record

    def ensure_indexes(self, wait_s: float = 30.0) -> None:
        """Rebuild the Redis indexes from disk when Redis lost them (no marker key)."""
        if self.redis.exists(INDEX_MARKER):
            return
        token = secrets.token_hex(8)
        if self.redis.set(PREFIX + "indexes:rebuilding", token, nx=True, ex=300):
            try:
                self.rebuild_indexes()
            finally:
                self.redis.delete(PREFIX + "indexes:rebuilding")
            return
        deadline = time.monotonic() + wait_s
        while time.monotonic() < deadline and not self.redis.exists(INDEX_MARKER):
            time.sleep(0.05)

    def rebuild_indexes(self) -> int:
        """Recreate every index, idempotency key and metric counter from the records; returns the job count."""
        started = time.monotonic()
        self.finish_deletions()
        pipe = self.redis.pipeline(transaction=False)
        for key in self.redis.scan_iter(match=PREFIX + "idx:*", count=1000):
            pipe.delete(key)
        pipe.delete(PREFIX + "metrics")
        pipe.execute()
        count = 0
        queued: list[str] = []
        pipe = self.redis.pipeline(transaction=False)
        for record in self._iter_records():
            self._index(record, previous_status=None, pipe=pipe)
            if record.terminal:
                self._count_finished(record, pipe)
            elif record.status == "queued":
                queued.append(record.id)
            count += 1
            if count % 500 == 0:
                pipe.execute()
        for batch in self._iter_batches():
            pipe.zadd(self._batch_index(batch.tenant), {batch.id: batch.created_at.timestamp()})
            if batch.idempotency_key and batch.fingerprint:
                ttl = int(self.settings.idempotency_ttl_s - (utc_now() - batch.created_at).total_seconds())
                if ttl > 0:
                    pipe.set(self._idem_key(batch.tenant, batch.idempotency_key), json.dumps(
                        {"state": "done", "kind": "batch", "id": batch.id, "fingerprint": batch.fingerprint}), ex=ttl)
        pipe.set(INDEX_MARKER, json.dumps({"rebuilt_at": time.time(), "jobs": count}))
        pipe.execute()
        if self.requeue is not None:
            for job_id in sorted(queued, key=lambda i: self.redis.zscore(PREFIX + "idx:all", i) or 0.0):
                try:
                    self.requeue(job_id)
                except Exception:
                    log.exception("could not queue job %s again after the rebuild", job_id)
        log.info("rebuilt job indexes from %d records in %.2f s", count, time.monotonic() - started)
        return count

    def list(self, *, tenant: str | None = None, status: str | None = None, batch_id: str | None = None,
             offset: int = 0, limit: int = 50) -> tuple[list[JobRecord], int]:
        """Jobs matching every given filter, newest first: (one page of records, total matching)."""
        self.ensure_indexes()
        keys = [f"{PREFIX}idx:tenant:{tenant}" if tenant is not None else PREFIX + "idx:all"]
        if status is not None:
            keys.append(f"{PREFIX}idx:status:{status}")
        if batch_id is not None:
            keys.append(f"{PREFIX}idx:batch:{batch_id}")
        if len(keys) == 1:
            key = keys[0]
        else:
            key = f"{PREFIX}tmp:list:{secrets.token_hex(8)}"
            pipe = self.redis.pipeline()
            pipe.zinterstore(key, keys, aggregate="MAX")
            pipe.expire(key, 30)
            pipe.execute()
        total = int(self.redis.zcard(key))
        ids = [i.decode() if isinstance(i, bytes) else i
               for i in self.redis.zrevrange(key, offset, offset + limit - 1)]
        if key.startswith(PREFIX + "tmp:"):
            self.redis.delete(key)
        records = []
        for job_id in ids:
            record = self._read(job_id)
            if record is None:  # deleted while listing, or a deletion that a killed process left unfinished
                for index in keys:
                    self.redis.zrem(index, job_id)
                continue
            if status is not None and record.status != status:
                # a stale index entry (a concurrent update raced a rebuild): repair it
                self.redis.zrem(f"{PREFIX}idx:status:{status}", job_id)
                continue
            records.append(record)
        return records, total

    def count_by_status(self) -> dict[str, int]:
        """Jobs per status over every tenant (from the indexes)."""
        self.ensure_indexes()
        pipe = self.redis.pipeline()
        for status in JOB_STATUSES:
            pipe.zcard(f"{PREFIX}idx:status:{status}")
        return dict(zip(JOB_STATUSES, (int(n) for n in pipe.execute())))

    # ------------------------------------------------------------------------------------------ batches

    @staticmethod
    def _batch_index(tenant: str) -> str:
        return f"{PREFIX}idx:batches:{tenant}"

    def create_batch(self, batch: BatchRecord) -> None:
        """Store a batch record and index it (its jobs are created separately, each with ``batch_id``)."""
        self.ensure_indexes()
        self._write_batch(batch)
        self.redis.zadd(self._batch_index(batch.tenant), {batch.id: batch.created_at.timestamp()})

    def _write_batch(self, batch: BatchRecord) -> None:
        atomic_write_text(self.batch_path(batch.id), batch.model_dump_json(indent=1))

    def _remove_batch(self, batch: BatchRecord) -> None:
        self.batch_path(batch.id).unlink(missing_ok=True)
        self.redis.zrem(self._batch_index(batch.tenant), batch.id)

    def list_batches(self, tenant: str, *, offset: int = 0, limit: int = 50) -> tuple[list[BatchRecord], int]:
        """The tenant's batches, newest first: (one page of records, total)."""
        self.ensure_indexes()
        key = self._batch_index(tenant)
        total = int(self.redis.zcard(key))
        batches = []
        for raw in self.redis.zrevrange(key, offset, offset + limit - 1):
            batch_id = raw.decode() if isinstance(raw, bytes) else raw
            batch = self.get_batch(batch_id, tenant)
            if batch is None:  # removed by a deletion that a killed process left half done
                self.redis.zrem(key, batch_id)
                continue
            batches.append(batch)
        return batches, total

    def get_batch(self, batch_id: str, tenant: str | None = None) -> BatchRecord | None:
        """The batch when it exists and belongs to ``tenant`` (None: any tenant)."""
        if not is_valid_id(batch_id):
            return None
        try:
            batch = BatchRecord.model_validate_json(self.batch_path(batch_id).read_text(encoding="utf-8"))
        except FileNotFoundError:
            return None
        if tenant is not None and batch.tenant != tenant:
            return None
        return batch

    def _iter_batches(self) -> Iterable[BatchRecord]:
        folder = self.data_dir / "batches"
        if not folder.is_dir():
            return
        for path in folder.glob("*.json"):
            try:
                yield BatchRecord.model_validate_json(path.read_text(encoding="utf-8"))
            except ValueError:
                log.exception("unreadable batch record %s", path)

    # ------------------------------------------------------------------------------------------ idempotency

    @staticmethod
    def _idem_key(tenant: str, key_hash: str) -> str:
        return f"{PREFIX}idem:{tenant}:{key_hash}"

    def claim_idempotency(self, tenant: str, key_hash: str) -> IdempotencyState | None:
        """Claim a key for a new request (SET NX). None: claimed, go ahead; else what the key already is."""
        self.ensure_indexes()
        name = self._idem_key(tenant, key_hash)
        if self.redis.set(name, json.dumps({"state": "in_flight", "since": time.time()}), nx=True,
                          ex=IDEMPOTENCY_IN_FLIGHT_TTL_S):
            return None
        raw = self.redis.get(name)
        if raw is None:  # expired between the two calls: try once more
            return self.claim_idempotency(tenant, key_hash)
        data = json.loads(raw)
        return IdempotencyState(state=data["state"], kind=data.get("kind"), id=data.get("id"),
                                fingerprint=data.get("fingerprint"))

    def complete_idempotency(self, tenant: str, key_hash: str, kind: str, object_id: str, fingerprint: str) -> None:
        """Remember that this key created ``object_id`` from a request with this fingerprint."""
        self.redis.set(self._idem_key(tenant, key_hash), json.dumps(
            {"state": "done", "kind": kind, "id": object_id, "fingerprint": fingerprint}),
            ex=self.settings.idempotency_ttl_s)

    def release_idempotency(self, tenant: str, key_hash: str) -> None:
        """Forget an in-flight claim (the request failed; the client may retry with the same key)."""
        self.redis.delete(self._idem_key(tenant, key_hash))

    # ------------------------------------------------------------------------------------------ live state

    def request_cancel(self, job_id: str) -> None:
        """Raise the job's cancel flag (checked by the running attempt's ``should_cancel``)."""
        self.redis.set(f"{PREFIX}cancel:{job_id}", "1", ex=int(self.settings.effective_visibility_timeout_s) + 3600)

    def cancel_flag(self, job_id: str) -> bool:
        """True when the job's cancel flag is up."""
        return bool(self.redis.exists(f"{PREFIX}cancel:{job_id}"))

    def acquire_lease(self, job_id: str, attempt_id: str) -> bool:
        """Take the job's run lease for this attempt; False while another live attempt holds it."""
        return bool(self.redis.set(f"{PREFIX}lease:{job_id}", attempt_id, nx=True,
                                   px=int(self.settings.job_lease_s * 1000)))

    def renew_lease(self, job_id: str, attempt_id: str) -> bool:
        """Extend the lease if this attempt holds it (or take it again if Redis lost it); False if another has it."""
        key = f"{PREFIX}lease:{job_id}"
        script = ("local v = redis.call('get', KEYS[1]) "
                  "if v == ARGV[1] then return redis.call('pexpire', KEYS[1], ARGV[2]) end "
                  "if not v then redis.call('set', KEYS[1], ARGV[1], 'PX', ARGV[2]) return 1 end "
                  "return 0")
        return bool(self.redis.eval(script, 1, key, attempt_id, int(self.settings.job_lease_s * 1000)))

    def orphaned_jobs(self) -> list[str]:
        """Running jobs whose attempt died (no lease), each returned once per dead attempt, to send again.

        An attempt takes the lease before it marks the job running and releases it only after recording
        the end, so "running without a lease" means the worker running it was killed. The broker would
        redeliver its message only after the visibility timeout (hours); re-sending now lets any live
        worker resume the job within about one lease period.
        """
        orphans = []
        for raw in self.redis.zrange(f"{PREFIX}idx:status:running", 0, -1):
            job_id = raw.decode() if isinstance(raw, bytes) else raw
            if self.redis.exists(f"{PREFIX}lease:{job_id}"):
                continue
            record = self.get(job_id)
            if record is None or record.status != "running":
                continue
            claim = f"{PREFIX}requeued:{job_id}:{record.attempt_id}"
            if self.redis.set(claim, "1", nx=True, ex=int(self.settings.effective_visibility_timeout_s)):
                orphans.append(job_id)
        return orphans

    def release_lease(self, job_id: str, attempt_id: str) -> None:
        """Drop the lease if this attempt holds it."""
        script = "if redis.call('get', KEYS[1]) == ARGV[1] then return redis.call('del', KEYS[1]) else return 0 end"
        self.redis.eval(script, 1, f"{PREFIX}lease:{job_id}", attempt_id)

    def beat_worker(self, name: str, info: dict[str, Any]) -> None:
        """Announce a live worker (``/readyz`` and ``/metrics`` count recent beats)."""
        pipe = self.redis.pipeline()
        pipe.zadd(PREFIX + "workers", {name: time.time()})
        pipe.hset(PREFIX + "workers:info", name, json.dumps(info))
        pipe.execute()

    def remove_worker(self, name: str) -> None:
        """Forget a worker that shut down cleanly."""
        pipe = self.redis.pipeline()
        pipe.zrem(PREFIX + "workers", name)
        pipe.hdel(PREFIX + "workers:info", name)
        pipe.execute()

    def alive_workers(self) -> list[str]:
        """Workers whose last beat is at most three heartbeat periods old."""
        since = time.time() - 3 * self.settings.worker_heartbeat_s
        return [n.decode() if isinstance(n, bytes) else n
                for n in self.redis.zrangebyscore(PREFIX + "workers", since, "+inf")]

    # ------------------------------------------------------------------------------------------ metrics

    @staticmethod
    def _count_finished(record: JobRecord, client: Any) -> None:
        key = PREFIX + "metrics"
        client.hincrby(key, f"finished:{record.status}", 1)
        if record.summary is not None:
            client.hincrby(key, "frames_total", int(record.summary.frames))
        if record.started_at is not None and record.finished_at is not None:
            duration = max((record.finished_at - record.started_at).total_seconds(), 0.0)
            client.hincrbyfloat(key, "duration_sum", duration)
            client.hincrby(key, "duration_count", 1)
            for bound in DURATION_BUCKETS_S:
                if duration <= bound:
                    client.hincrby(key, f"duration_le:{bound:g}", 1)

    def metric_counters(self) -> dict[str, float]:
        """The cumulative counters (finished jobs per status, frames, duration histogram)."""
        self.ensure_indexes()
        raw = self.redis.hgetall(PREFIX + "metrics")
        return {(k.decode() if isinstance(k, bytes) else k): float(v) for k, v in raw.items()}

    def queue_depth(self) -> int:
        """Messages waiting in the broker's queue list (jobs not yet taken by a worker)."""
        return int(self.redis.llen(self.settings.queue))


def fingerprint(*parts: Any) -> str:
    """A stable digest of a request's content (params, input identity) for idempotency checks."""
    blob = json.dumps(parts, sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(blob.encode("utf-8")).hexdigest()


def remove_tree(path: Path) -> None:
    """Delete a folder (or file, or link) if it exists; errors are logged, not raised."""
    try:
        if path.is_symlink() or path.is_file():
            path.unlink()
        elif path.exists():
            shutil.rmtree(path)
    except OSError:
        log.warning("could not remove %s", path, exc_info=True)


def swap_symlink(link: Path, target: Path) -> None:
    """Point ``link`` at ``target`` (relative) atomically: a reader sees the old or the new target."""
    tmp = link.with_name(f".{link.name}.{secrets.token_hex(4)}.tmp")
    os.symlink(os.path.relpath(target, link.parent), tmp)
    os.replace(tmp, link)
