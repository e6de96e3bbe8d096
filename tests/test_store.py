"""The job store: durable records on disk, Redis indexes rebuilt when Redis lost them, locks, leases."""

from __future__ import annotations

import json
import threading

import redis

from api_schemas.jobs import JobInput, JobParams, JobSummary
from services.embedded import start_redis
from services.store import (
    BatchRecord,
    JobRecord,
    JobStore,
    fingerprint,
    hash_idempotency_key,
    new_id,
    swap_symlink,
    utc_now,
)


def _record(tenant: str = "t1", status: str = "queued", batch_id: str | None = None, **extra) -> JobRecord:
    return JobRecord(id=new_id(), status=status, created_at=utc_now(), params=JobParams(),
                     input=JobInput(kind="uri", name="/data/x.mcap"), tenant=tenant, batch_id=batch_id,
                     input_path="/data/x.mcap", **extra)


def _finish(record: JobRecord, frames: int = 10) -> None:
    record.status = "succeeded"
    record.started_at = record.created_at
    record.finished_at = utc_now()
    record.summary = JobSummary(frames=frames, pairs=frames - 1, estimators=["classical"],
                                primary_estimator="classical", path_length_m=1.0, duration_s=1.0, processing_s=0.5)


def test_records_are_durable_json_and_survive_a_new_store(isolated_settings):
    store = JobStore(isolated_settings)
    record = _record()
    store.create(record)
    path = store.record_path(record.id)
    assert json.loads(path.read_text())["id"] == record.id
    reopened = JobStore(isolated_settings)  # a restarted API or worker
    assert reopened.get(record.id) == record
    updated = reopened.update(record.id, lambda r: setattr(r, "status", "running"))
    assert updated.status == "running" and store.get(record.id).status == "running"
    assert not [p for p in path.parent.iterdir() if p.name.endswith(".tmp")]
    assert store.get("0" * 32) is None and store.get("../../etc/passwd") is None
    assert store.get_for_tenant(record.id, "someone-else") is None
    assert store.get_for_tenant(record.id, "t1").id == record.id


def test_indexes_filter_by_tenant_status_batch_and_page(isolated_settings):
    store = JobStore(isolated_settings)
    batch = new_id()
    records = [_record("a"), _record("a", batch_id=batch), _record("a", batch_id=batch), _record("b")]
    for r in records:
        store.create(r)
    store.update(records[1].id, lambda r: _finish(r))
    items, total = store.list(tenant="a")
    assert total == 3 and [r.id for r in items] == [r.id for r in records[2::-1]]
    assert [r.id for r in store.list(tenant="a", status="succeeded")[0]] == [records[1].id]
    assert store.list(tenant="a", status="queued")[1] == 2
    assert {r.id for r in store.list(tenant="a", batch_id=batch)[0]} == {records[1].id, records[2].id}
    assert store.list(tenant="b", batch_id=batch)[1] == 0
    page, total = store.list(tenant="a", offset=1, limit=1)
    assert total == 3 and [r.id for r in page] == [records[1].id]
    assert store.count_by_status()["queued"] == 3 and store.count_by_status()["succeeded"] == 1


def test_lost_redis_state_is_rebuilt_from_the_records(isolated_settings):
    store = JobStore(isolated_settings)
    done = _record("a", idempotency_key=hash_idempotency_key("key-1"), fingerprint=fingerprint("x"))
    store.create(done)
    store.update(done.id, lambda r: _finish(r, frames=12))
    still_queued = _record("a")
    store.create(still_queued)
    batch = BatchRecord(id=new_id(), tenant="a", created_at=utc_now(), params=JobParams(), job_ids=[done.id],
                        idempotency_key=hash_idempotency_key("batch-key"), fingerprint="fp")
    store.create_batch(batch)
    counters_before = store.metric_counters()
    assert counters_before["frames_total"] == 12

    store.redis.flushdb()  # Redis lost everything (no AOF, a flush, a new instance): the queue too
    requeued = []
    fresh = JobStore(isolated_settings, requeue=requeued.append)
    items, total = fresh.list(tenant="a")
    assert requeued == [still_queued.id]  # the queued job is sent again, the finished one is not
    assert total == 2 and done.id in {r.id for r in items}
    assert [r.id for r in fresh.list(tenant="a", status="succeeded")[0]] == [done.id]
    assert fresh.metric_counters() == counters_before
    replay = fresh.claim_idempotency("a", hash_idempotency_key("key-1"))
    assert replay is not None and replay.state == "done" and replay.id == done.id and replay.kind == "job"
    batch_replay = fresh.claim_idempotency("a", hash_idempotency_key("batch-key"))
    assert batch_replay.kind == "batch" and batch_replay.id == batch.id
    assert fresh.claim_idempotency("a", hash_idempotency_key("new-key")) is None  # claimed
    assert fresh.claim_idempotency("a", hash_idempotency_key("new-key")).state == "in_flight"


def test_records_survive_a_redis_restart_with_and_without_aof(tmp_path, isolated_settings):
    for appendonly in (True, False):
        server = start_redis(tmp_path / f"redis-{appendonly}", appendonly=appendonly)
        settings = isolated_settings.model_copy(update={"redis_url": server.url,
                                                        "data_dir": tmp_path / f"data-{appendonly}"})
        store = JobStore(settings)
        record = _record("r")
        store.create(record)
        client = redis.Redis.from_url(server.url)
        client.set("tgvo:probe", "1")
        if appendonly:
            client.execute_command("BGREWRITEAOF")
        port = server.port
        server.stop()
        server = start_redis(tmp_path / f"redis-{appendonly}", port=port, appendonly=appendonly)
        try:
            assert bool(redis.Redis.from_url(server.url).exists("tgvo:probe")) is appendonly
            again = JobStore(settings)
            assert [r.id for r in again.list(tenant="r")[0]] == [record.id]
            assert again.get(record.id).status == "queued"
        finally:
            server.stop()


def test_updates_under_the_lock_lose_nothing(isolated_settings):
    store = JobStore(isolated_settings)
    record = _record()
    store.create(record)

    def bump() -> None:
        local = JobStore(isolated_settings)
        for _ in range(20):
            local.update(record.id, lambda r: setattr(r, "attempts", r.attempts + 1))

    threads = [threading.Thread(target=bump) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert store.get(record.id).attempts == 80


def test_a_stale_status_entry_is_repaired_on_listing(isolated_settings):
    store = JobStore(isolated_settings)
    record = _record("s")
    store.create(record)
    store.update(record.id, lambda r: setattr(r, "status", "running"))
    store.redis.zadd("tgvo:idx:status:queued", {record.id: 1.0})  # as if a rebuild raced the update
    assert store.list(tenant="s", status="queued")[0] == []
    assert store.redis.zscore("tgvo:idx:status:queued", record.id) is None
    assert [r.id for r in store.list(tenant="s", status="running")[0]] == [record.id]


def test_leases_and_orphaned_running_jobs(isolated_settings):
    store = JobStore(isolated_settings.model_copy(update={"job_lease_s": 0.3}))
    record = _record(status="running", attempt_id="a1")
    store.create(record)
    assert store.acquire_lease(record.id, "a1")
    assert not store.acquire_lease(record.id, "a2")
    assert store.renew_lease(record.id, "a1") and not store.renew_lease(record.id, "a2")
    assert store.orphaned_jobs() == []  # its attempt is alive
    store.release_lease(record.id, "a2")  # not the holder: no effect
    assert store.redis.exists(f"tgvo:lease:{record.id}")
    store.release_lease(record.id, "a1")
    assert store.orphaned_jobs() == [record.id]  # running, nobody holds it: send it again...
    assert store.orphaned_jobs() == []  # ...once per dead attempt
    store.update(record.id, lambda r: setattr(r, "attempt_id", "a2"))
    assert store.orphaned_jobs() == [record.id]  # the next attempt died as well
    assert store.renew_lease(record.id, "a3")  # a holder whose key Redis lost takes it back
    assert not store.acquire_lease(record.id, "a4")


def test_swap_symlink_replaces_the_target_atomically(tmp_path):
    first, second = tmp_path / "runs" / "1" / "out", tmp_path / "runs" / "2" / "out"
    for folder, text in ((first, "one"), (second, "two")):
        folder.mkdir(parents=True)
        (folder / "a.txt").write_text(text)
    link = tmp_path / "artifacts"
    swap_symlink(link, first)
    assert (link / "a.txt").read_text() == "one"
    swap_symlink(link, second)
    assert (link / "a.txt").read_text() == "two" and link.is_symlink()
    assert not link.readlink().is_absolute()  # relative: the data dir can move or be mounted elsewhere
    assert sorted(p.name for p in tmp_path.iterdir()) == ["artifacts", "runs"]
