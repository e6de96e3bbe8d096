"""Deleting finished jobs: real Redis, a real Celery worker, the real pipeline on tiny sequences."""

from __future__ import annotations

import json
import os

from services.store import JobStore
from tests.service_helpers import wait_job, wait_record
from tests.service_inputs import folder_sequence, sequence_zip

SMALL = {"outputs": {"mcap": False, "html": False, "plots": False}}


def _upload(client, path, params=None, headers=None):
    with open(path, "rb") as fh:
        return client.post("/v1/jobs", files={"file": (path.name, fh, "application/zip")},
                           data={"params": json.dumps(params or SMALL)}, headers=headers or {})


def test_deleting_an_uploaded_job_removes_its_record_input_and_artifacts(api, thread_worker, service_settings,
                                                                         tmp_path):
    client = api.client(tenant="deleter")
    kept = wait_job(client, _upload(client, sequence_zip(tmp_path, frames=4, seed=1)).json()["id"])
    job = wait_job(client, _upload(client, sequence_zip(tmp_path, frames=4, seed=2)).json()["id"])
    assert job["status"] == kept["status"] == "succeeded"
    jobs = service_settings.resolved_data_dir / "jobs"
    assert (jobs / job["id"] / "input").is_dir() and (jobs / job["id"] / "artifacts" / "report.json").is_file()
    assert client.get("/v1/jobs").json()["total"] == 2

    response = client.delete(f"/v1/jobs/{job['id']}")
    assert response.status_code == 204 and response.content == b""
    assert client.get(f"/v1/jobs/{job['id']}").status_code == 404
    assert client.get(f"/v1/jobs/{job['id']}/artifacts/report.json").status_code == 404
    assert not (jobs / job["id"]).exists()
    assert not any((service_settings.resolved_data_dir / "trash").iterdir())
    listing = client.get("/v1/jobs").json()
    assert listing["total"] == 1 and [j["id"] for j in listing["items"]] == [kept["id"]]
    assert client.get("/v1/jobs", params={"status": "succeeded"}).json()["total"] == 1
    again = client.delete(f"/v1/jobs/{job['id']}")
    assert again.status_code == 404 and again.json()["error"]["code"] == "not_found"
    # the other job is untouched, artifacts and all
    assert client.get(f"/v1/jobs/{kept['id']}/artifacts/report.json").status_code == 200


def test_an_input_uri_stays_and_another_tenant_cannot_delete(api, thread_worker, input_root):
    owner, stranger = api.client(tenant="uri-owner"), api.client(tenant="uri-stranger")
    folder = folder_sequence(input_root / "delete-uri-seq", frames=4)
    files_before = sorted(p.relative_to(folder) for p in folder.rglob("*"))
    job = wait_job(owner, owner.post("/v1/jobs", json={"input_uri": str(folder), "params": SMALL}).json()["id"])
    assert job["status"] == "succeeded"
    refused = stranger.delete(f"/v1/jobs/{job['id']}")
    assert refused.status_code == 404  # someone else's job is simply not found
    assert owner.get(f"/v1/jobs/{job['id']}").status_code == 200
    assert owner.delete(f"/v1/jobs/{job['id']}").status_code == 204
    assert owner.get(f"/v1/jobs/{job['id']}").status_code == 404
    assert sorted(p.relative_to(folder) for p in folder.rglob("*")) == files_before  # the shared input stays
    assert owner.delete("/v1/jobs/not-an-id").status_code == 404


def test_a_running_job_is_refused_until_it_is_cancelled(api, thread_worker, service_settings, input_root):
    client = api.client(tenant="active-deleter")
    folder = folder_sequence(input_root / "delete-long-500", frames=500, size=(96, 320), seed=5)
    job = client.post("/v1/jobs", json={"input_uri": str(folder), "params": SMALL}).json()
    wait_record(service_settings.resolved_data_dir, job["id"],
                lambda r: r["status"] == "running" and r["progress"]["stage"] == "classical")
    refused = client.delete(f"/v1/jobs/{job['id']}")
    assert refused.status_code == 409 and refused.json()["error"]["code"] == "job_active"
    assert "running" in refused.json()["error"]["message"] and "cancel" in refused.json()["error"]["message"]
    assert client.post(f"/v1/jobs/{job['id']}/cancel").status_code == 202
    assert wait_job(client, job["id"])["status"] == "cancelled"
    assert client.delete(f"/v1/jobs/{job['id']}").status_code == 204
    assert client.get(f"/v1/jobs/{job['id']}").status_code == 404


def test_a_deleted_job_leaves_its_batch_and_the_last_one_takes_the_batch(api, thread_worker, input_root):
    client = api.client(tenant="batch-deleter")
    folders = [folder_sequence(input_root / f"delete-batch-{s}", frames=4, seed=s) for s in (1, 2)]
    batch = client.post("/v1/batches", json={"input_uris": [str(f) for f in folders], "params": SMALL}).json()
    first, second = batch["job_ids"]
    for job_id in (first, second):
        assert wait_job(client, job_id)["status"] == "succeeded"
    assert client.delete(f"/v1/jobs/{first}").status_code == 204
    view = client.get(f"/v1/batches/{batch['id']}").json()
    assert view["job_ids"] == [second] and view["counts"]["succeeded"] == 1 and sum(view["counts"].values()) == 1
    assert client.get("/v1/jobs", params={"batch_id": batch["id"]}).json()["total"] == 1
    assert client.delete(f"/v1/jobs/{second}").status_code == 204
    assert client.get(f"/v1/batches/{batch['id']}").status_code == 404
    assert client.get("/v1/batches").json()["total"] == 0


def test_a_deletion_cut_short_after_the_rename_is_finished_later(api, thread_worker, service_settings, input_root):
    # a process killed right after moving the folder to trash/ leaves index entries behind; the next listing
    # drops them and the next deletion (or an index rebuild) finishes the work
    client = api.client(tenant="crash-deleter")
    folder = folder_sequence(input_root / "delete-crash-seq", frames=4)
    ids = [wait_job(client, client.post("/v1/jobs", json={"input_uri": str(folder), "params": SMALL}).json()["id"])["id"]
           for _ in range(2)]
    data_dir = service_settings.resolved_data_dir
    trash = data_dir / "trash"
    trash.mkdir(exist_ok=True)
    os.replace(data_dir / "jobs" / ids[0], trash / f"{ids[0]}.cut")  # what JobStore.delete does first
    assert client.get(f"/v1/jobs/{ids[0]}").status_code == 404
    listing = client.get("/v1/jobs").json()
    assert [j["id"] for j in listing["items"]] == [ids[1]]
    store = JobStore(service_settings)
    assert store.redis.zscore("tgvo:idx:tenant:crash-deleter", ids[0]) is None  # the listing repaired it
    assert store.redis.zscore("tgvo:idx:status:succeeded", ids[0]) is not None  # not yet: another index
    assert client.delete(f"/v1/jobs/{ids[1]}").status_code == 204  # finishes both deletions
    assert not any(trash.iterdir())
    assert store.redis.zscore("tgvo:idx:status:succeeded", ids[0]) is None
    assert client.get("/v1/jobs").json()["total"] == 0


def test_a_batch_is_deleted_whole_once_every_job_has_finished(api, thread_worker, service_settings, input_root):
    client, stranger = api.client(tenant="batch-remover"), api.client(tenant="batch-stranger")
    folders = [folder_sequence(input_root / "delete-whole-500", frames=500, size=(96, 320), seed=5),
               folder_sequence(input_root / "delete-whole-4", frames=4)]
    batch = client.post("/v1/batches", json={"input_uris": [str(f) for f in folders], "params": SMALL}).json()
    long_job, short_job = batch["job_ids"]
    wait_record(service_settings.resolved_data_dir, long_job, lambda r: r["status"] == "running")
    refused = client.delete(f"/v1/batches/{batch['id']}")
    assert refused.status_code == 409 and long_job in refused.json()["error"]["message"]
    assert [client.get(f"/v1/jobs/{i}").status_code for i in batch["job_ids"]] == [200, 200]  # nothing deleted
    assert client.post(f"/v1/jobs/{long_job}/cancel").status_code == 202
    assert [wait_job(client, i)["status"] for i in batch["job_ids"]] == ["cancelled", "succeeded"]
    assert stranger.delete(f"/v1/batches/{batch['id']}").status_code == 404
    assert client.delete(f"/v1/batches/{batch['id']}").status_code == 204
    assert client.get(f"/v1/batches/{batch['id']}").status_code == 404
    assert [client.get(f"/v1/jobs/{i}").status_code for i in batch["job_ids"]] == [404, 404]
    assert client.get("/v1/batches").json()["total"] == 0
    assert not any((service_settings.resolved_data_dir / "jobs" / i).exists() for i in batch["job_ids"])
    assert client.delete(f"/v1/batches/{batch['id']}").status_code == 404


def test_replaying_the_key_of_a_deleted_job_says_so(api, thread_worker, input_root):
    client = api.client(tenant="replayer-of-deleted")
    folder = folder_sequence(input_root / "delete-replay-seq", frames=4)
    body = {"input_uri": str(folder), "params": SMALL}
    job = client.post("/v1/jobs", json=body, headers={"Idempotency-Key": "once"}).json()
    assert wait_job(client, job["id"])["status"] == "succeeded"
    assert client.delete(f"/v1/jobs/{job['id']}").status_code == 204
    replay = client.post("/v1/jobs", json=body, headers={"Idempotency-Key": "once"})
    assert replay.status_code == 422 and "deleted" in replay.json()["error"]["message"]
    assert client.get("/v1/jobs").json()["total"] == 0  # the replay created nothing
