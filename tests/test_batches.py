"""Batches: many inputs, one params; counted per status and tabulated, on real worker processes."""

from __future__ import annotations

import json
import time

from services.store import JobStore
from tests.service_helpers import wait_job, wait_record
from tests.service_inputs import folder_sequence, sequence_zip

SMALL = {"estimator": "classical", "outputs": {"mcap": False, "html": False, "plots": False}}


def _wait_batch(client, batch_id: str, timeout: float = 150.0, explain=lambda batch: "") -> dict:
    """The batch once finished; on timeout, fails with its counts and ``explain(batch)``."""
    deadline = time.monotonic() + timeout
    while True:
        batch = client.get(f"/v1/batches/{batch_id}").json()
        if batch["finished"]:
            return batch
        assert time.monotonic() < deadline, f"batch unfinished after {timeout} s: {batch['counts']}\n{explain(batch)}"
        time.sleep(0.1)


def _broker_state(settings, workers, batch: dict) -> str:
    """Where the unfinished jobs of ``batch`` are: their records, the broker's queue and unacked messages, and
    the end of each worker's log (an intermittent stuck job was seen once in CI; this is what to look at)."""
    store = JobStore(settings)
    stuck = [store.get(row["job_id"]) for row in batch["jobs"] if row["status"] in ("queued", "running")]
    unacked = store.redis.hgetall("unacked")
    lines = [f"queue depth {store.queue_depth()}, unacked messages {len(unacked)}"]
    for record in stuck:
        in_unacked = any(record.id.encode() in message for message in unacked.values())
        lines.append(f"job {record.id}: {record.status}, attempts {record.attempts}, worker {record.worker}, "
                     f"message unacked: {in_unacked}")
    for proc in workers.processes:
        lines.append(f"--- worker pid {proc.pid} (exit {proc.poll()}):\n{workers.log(proc)[-3000:]}")
    return "\n".join(lines)


def test_a_batch_of_20_small_jobs_on_two_worker_processes(api, isolated_settings, worker_processes):
    settings = isolated_settings
    folders = [folder_sequence(settings.input_roots[0] / f"seq{i}", frames=4, seed=i) for i in range(4)]
    uris = [str(folders[i % 4]) for i in range(20)]
    factory = type(api)(settings)
    try:
        client = factory.client()
        worker_processes.start(settings, concurrency=2, pool="prefork")
        response = client.post("/v1/batches", json={"input_uris": uris, "params": SMALL})
        assert response.status_code == 202, response.text
        batch = response.json()
        assert response.headers["location"] == f"/v1/batches/{batch['id']}"
        assert len(batch["job_ids"]) == 20 == len(set(batch["job_ids"]))
        assert sum(batch["counts"].values()) == 20
        final = _wait_batch(client, batch["id"], explain=lambda b: _broker_state(settings, worker_processes, b))
        assert final["counts"] == {"queued": 0, "running": 0, "succeeded": 20, "failed": 0, "cancelled": 0}
        assert [row["job_id"] for row in final["jobs"]] == batch["job_ids"]
        for row, uri in zip(final["jobs"], uris):
            assert row["input"] == uri and row["frames"] == 4
            assert row["ate_rmse_m"] is not None and row["ate_rmse_m"] < 0.1
            assert row["gt_path_length_m"] > 0 and row["processing_s"] > 0
        listed = client.get("/v1/jobs", params={"batch_id": batch["id"], "limit": 100}).json()
        assert listed["total"] == 20 and {j["batch_id"] for j in listed["items"]} == {batch["id"]}
        store = JobStore(settings)
        records = [store.get(job_id) for job_id in batch["job_ids"]]
        assert all(r.attempts == 1 for r in records)  # every job ran exactly once
        assert len({r.worker for r in records}) == 2  # ... spread over both worker processes
        assert store.queue_depth() == 0
    finally:
        factory.close()


def test_a_batch_of_uploads_and_its_idempotent_replay(api, thread_worker, tmp_path):
    client = api.client(tenant="batch-uploader")
    archives = [sequence_zip(tmp_path, frames=4, seed=s) for s in (1, 2)]

    def post(key: str):
        files = [("file", (a.name, a.read_bytes(), "application/zip")) for a in archives]
        return client.post("/v1/batches", files=files, data={"params": json.dumps(SMALL)},
                           headers={"Idempotency-Key": key})

    first = post("batch-1")
    assert first.status_code == 202, first.text
    batch = first.json()
    assert [row["input"] for row in batch["jobs"]] == [a.name for a in archives]
    replay = post("batch-1")
    assert replay.status_code == 202 and replay.json()["id"] == batch["id"]
    for job_id in batch["job_ids"]:
        assert wait_job(client, job_id)["status"] == "succeeded"
    final = client.get(f"/v1/batches/{batch['id']}").json()
    assert final["finished"] and final["counts"]["succeeded"] == 2
    assert client.get("/v1/jobs").json()["total"] == 2  # the replay created nothing


def test_a_batch_is_all_or_nothing(api, input_root, tmp_path):
    client = api.client(tenant="batch-checker")
    inside = folder_sequence(input_root / "batch-inside", frames=2)
    outside = folder_sequence(tmp_path / "outside", frames=2)
    refused = client.post("/v1/batches", json={"input_uris": [str(inside), str(outside)], "params": SMALL})
    assert refused.status_code == 403
    assert client.post("/v1/batches", json={"input_uris": [], "params": SMALL}).status_code == 422
    assert client.post("/v1/batches", json={"input_uris": [str(inside)], "params": {"stride": -1}}).status_code == 422
    assert client.get("/v1/jobs").json()["total"] == 0  # nothing half-created
    other = api.client(tenant="batch-outsider")
    created = client.post("/v1/batches", json={"input_uris": [str(inside)], "params": SMALL}).json()
    assert other.get(f"/v1/batches/{created['id']}").status_code == 404


def test_batches_are_listed_newest_first_and_survive_an_index_rebuild(api, isolated_settings):
    # no worker consumes isolated_settings' queue: the jobs stay queued, which is all a listing needs
    lister_api = type(api)(isolated_settings)
    try:
        client = lister_api.client()
        folder = folder_sequence(isolated_settings.input_roots[0] / "listed", frames=2)
        ids = [client.post("/v1/batches", json={"input_uris": [str(folder)] * n, "params": SMALL}).json()["id"]
               for n in (1, 2, 3)]
        page = client.get("/v1/batches", params={"limit": 2}).json()
        assert page["total"] == 3 and page["next_cursor"] == "2"
        assert [b["id"] for b in page["items"]] == ids[:0:-1]  # newest first
        assert [(b["jobs"], b["counts"]["queued"], b["finished"]) for b in page["items"]] == [(3, 3, False),
                                                                                            (2, 2, False)]
        rest = client.get("/v1/batches", params={"limit": 2, "cursor": "2"}).json()
        assert [b["id"] for b in rest["items"]] == ids[:1] and rest["next_cursor"] is None
        assert client.get("/v1/batches", params={"cursor": "x"}).status_code == 422
        assert client.get("/v1/batches", params={"cursor": "\u00b9"}).status_code == 422  # isdigit() says yes
        # Redis loses its indexes: the listing is rebuilt from the batch records on disk
        import redis

        from services.store import INDEX_MARKER

        r = redis.Redis.from_url(isolated_settings.redis_url)
        r.delete(*r.keys("tgvo:idx:*"), INDEX_MARKER)
        again = client.get("/v1/batches", params={"limit": 10}).json()
        assert [b["id"] for b in again["items"]] == ids[::-1] and again["total"] == 3
    finally:
        lister_api.close()


def test_another_tenant_lists_none_of_these_batches(api, input_root):
    owner, stranger = api.client(tenant="batch-owner-listed"), api.client(tenant="batch-stranger-listed")
    folder = folder_sequence(input_root / "listed-owner", frames=2)
    created = owner.post("/v1/batches", json={"input_uris": [str(folder)], "params": SMALL}).json()
    assert [b["id"] for b in owner.get("/v1/batches").json()["items"]] == [created["id"]]
    assert stranger.get("/v1/batches").json() == {"items": [], "total": 0, "next_cursor": None}


def test_cancelling_a_batch_stops_its_unfinished_jobs_and_keeps_the_finished_one(api, thread_worker,
                                                                                 service_settings, input_root):
    client, stranger = api.client(tenant="batch-canceller"), api.client(tenant="batch-cancel-stranger")
    folders = [folder_sequence(input_root / "cancel-batch-4", frames=4),
               folder_sequence(input_root / "cancel-batch-500a", frames=500, size=(96, 320), seed=5),
               folder_sequence(input_root / "cancel-batch-500b", frames=500, size=(96, 320), seed=6)]
    batch = client.post("/v1/batches", json={"input_uris": [str(f) for f in folders], "params": SMALL}).json()
    done, running, queued = batch["job_ids"]  # one solo worker takes them in order
    wait_record(service_settings.resolved_data_dir, running, lambda r: r["status"] == "running")
    assert client.get(f"/v1/jobs/{done}").json()["status"] == "succeeded"
    assert stranger.post(f"/v1/batches/{batch['id']}/cancel").status_code == 404
    assert client.get(f"/v1/jobs/{queued}").json()["status"] == "queued"  # the stranger changed nothing

    response = client.post(f"/v1/batches/{batch['id']}/cancel")
    assert response.status_code == 202, response.text
    view = response.json()
    assert view["counts"]["succeeded"] == 1 and view["counts"]["queued"] == 0
    assert [row["status"] for row in view["jobs"]][2] == "cancelled"  # a queued job is cancelled at once
    final = _wait_batch(client, batch["id"])
    assert [row["status"] for row in final["jobs"]] == ["succeeded", "cancelled", "cancelled"]
    assert client.get(f"/v1/jobs/{running}").json()["cancel_requested"] is True
    assert client.get(f"/v1/jobs/{done}/artifacts/report.json").status_code == 200  # results kept
    again = client.post(f"/v1/batches/{batch['id']}/cancel")
    assert again.status_code == 409 and again.json()["error"]["code"] == "batch_finished"
    assert client.post("/v1/batches/not-a-batch/cancel").status_code == 404
    # the worker goes on with other work once the cancelled batch is out of its way
    after = client.post("/v1/jobs", json={"input_uri": str(folders[0]), "params": SMALL}).json()
    assert wait_job(client, after["id"])["status"] == "succeeded"
