"""The job API end to end: real Redis, a real Celery worker, the real pipeline on tiny sequences."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap

import pytest

from api_schemas.jobs import JobReport
from model.trajectory import read_kitti, read_tum
from tests.service_helpers import RecordWatcher, wait_job, wait_record
from tests.service_inputs import folder_sequence, sequence_mcap, sequence_zip

SMALL = {"outputs": {"mcap": False, "html": False, "plots": False}}  # when the artifacts are not the point
EXPECTED_ARTIFACTS = {"trajectory.kitti.txt", "trajectory.tum", "trajectory.mcap", "report.json", "report.html",
                      "params.json", "model_config.json", "top_view.png", "errors_vs_length.png",
                      "errors_vs_speed.png"}


@pytest.fixture(scope="module")
def long_folder(input_root):
    """A 500-frame sequence under the allowed input root (a couple of seconds of classical VO)."""
    return folder_sequence(input_root / "long-500", frames=500, size=(96, 320), seed=5)


def _upload(client, path, params=None, headers=None):
    with open(path, "rb") as fh:
        return client.post("/v1/jobs", files={"file": (path.name, fh, "application/octet-stream")},
                           data={"params": json.dumps(params or {})}, headers=headers or {})


def _check_succeeded_job(client, service_settings, job: dict, frames: int) -> dict:
    assert job["status"] == "succeeded", job["error"]
    names = {a["name"] for a in job["artifacts"]}
    assert EXPECTED_ARTIFACTS <= names
    for artifact in job["artifacts"]:
        response = client.get(artifact["url"])
        assert response.status_code == 200
        assert len(response.content) == artifact["size"] > 0
        assert response.headers["content-type"].split(";")[0] == artifact["media_type"]
    report = JobReport.model_validate_json(client.get(f"/v1/jobs/{job['id']}/artifacts/report.json").content)
    assert report.summary.frames == frames == job["summary"]["frames"]
    assert report.summary.evaluation is not None and "classical" in report.summary.evaluation
    assert job["summary"]["evaluation"]["classical"]["ate_rmse_m"] < 0.1
    job_dir = service_settings.resolved_data_dir / "jobs" / job["id"]
    trajectory = read_kitti(job_dir / "artifacts" / "trajectory.kitti.txt")
    assert len(trajectory) == frames and len(read_tum(job_dir / "artifacts" / "trajectory.tum")) == frames
    # exactly one attempt folder, the one the artifacts link names; no temporaries anywhere
    runs = list((job_dir / "runs").iterdir())
    assert len(runs) == 1 and (job_dir / "artifacts").resolve() == (runs[0] / "out").resolve()
    assert not [p for p in job_dir.rglob("*") if p.name.endswith(".tmp") or p.name == "work"]
    assert sorted(p.name for p in (runs[0] / "out").iterdir()) == sorted(names)
    return job


def test_zip_upload_goes_queued_running_succeeded_with_every_artifact(api, thread_worker, service_settings,
                                                                     tmp_path):
    client = api.client(tenant="zip-owner")
    archive = sequence_zip(tmp_path, frames=8)
    response = _upload(client, archive, {"estimator": "classical"})
    assert response.status_code == 202, response.text
    job = response.json()
    assert response.headers["location"] == f"/v1/jobs/{job['id']}"
    assert job["status"] == "queued" and job["input"]["kind"] == "upload" and job["tenant"] == "zip-owner"
    assert job["input"]["size"] == archive.stat().st_size
    with RecordWatcher(service_settings.resolved_data_dir, job["id"]) as watcher:
        final = wait_job(client, job["id"])
        seen = watcher.join()
    statuses = [s for s, _, _ in seen]
    assert statuses[0] in ("queued", "running") and statuses[-1] == "succeeded"
    running = [(stage, done) for status, stage, done in seen if status == "running"]
    stages = [stage for stage, _ in running]
    assert {"opening", "classical", "writing"} <= set(stages), seen
    assert stages.index("opening") < stages.index("classical") < stages.index("writing")
    assert len(running) >= 4  # progress advanced through the stages and within them
    _check_succeeded_job(client, service_settings, final, frames=8)
    assert final["attempts"] == 1 and final["started_at"] >= final["created_at"]


def test_mcap_upload_succeeds_and_carries_the_evaluation(api, thread_worker, service_settings, tmp_path):
    client = api.client(tenant="mcap-owner")
    log = sequence_mcap(tmp_path / "drive.mcap", frames=8)
    response = _upload(client, log, {"estimator": "classical"})
    assert response.status_code == 202, response.text
    final = wait_job(client, response.json()["id"])
    _check_succeeded_job(client, service_settings, final, frames=8)
    report = client.get(f"/v1/jobs/{final['id']}/artifacts/report.json").json()
    assert report["sequence"]["info"], "the MCAP reader's facts (topics chosen) are in the report"


def test_artifact_range_requests_answer_206(api, thread_worker, service_settings, input_root):
    client = api.client(tenant="range-reader")
    folder = folder_sequence(input_root / "range-seq", frames=6)
    response = client.post("/v1/jobs", json={"input_uri": folder.as_uri(), "params": {"outputs": {"mcap": False}}})
    assert response.status_code == 202, response.text
    job = wait_job(client, response.json()["id"])
    assert job["status"] == "succeeded" and job["input"]["kind"] == "uri"
    url = f"/v1/jobs/{job['id']}/artifacts/report.json"
    full = client.get(url).content
    part = client.get(url, headers={"Range": "bytes=5-24"})
    assert part.status_code == 206
    assert part.content == full[5:25]
    assert part.headers["content-range"] == f"bytes 5-24/{len(full)}"
    tail = client.get(url, headers={"Range": "bytes=-7"})
    assert tail.status_code == 206 and tail.content == full[-7:]
    assert client.get(url, headers={"Range": f"bytes={len(full) + 10}-"}).status_code == 416
    assert client.get(f"/v1/jobs/{job['id']}/artifacts/../job.json").status_code == 404
    assert client.get(f"/v1/jobs/{job['id']}/artifacts/nothing.txt").status_code == 404


def test_idempotency_key_replays_rejects_other_payloads_and_in_flight(api, service_settings, input_root):
    client = api.client(tenant="retrier")
    folder = folder_sequence(input_root / "idem-seq", frames=4)
    body = {"input_uri": str(folder), "params": {"stride": 1, "outputs": {"mcap": False}}}
    first = client.post("/v1/jobs", json=body, headers={"Idempotency-Key": "k-1"})
    assert first.status_code == 202
    again = client.post("/v1/jobs", json=body, headers={"Idempotency-Key": "k-1"})
    assert again.status_code == 202 and again.json()["id"] == first.json()["id"]
    assert again.headers["idempotent-replayed"] == "true"
    other = client.post("/v1/jobs", json={**body, "params": {"stride": 2}}, headers={"Idempotency-Key": "k-1"})
    assert other.status_code == 422 and other.json()["error"]["code"] == "idempotency_key_reused"
    # the same key under another tenant is a different key
    stranger = api.client(tenant="stranger")
    theirs = stranger.post("/v1/jobs", json=body, headers={"Idempotency-Key": "k-1"})
    assert theirs.status_code == 202 and theirs.json()["id"] != first.json()["id"]
    # a request still in flight under a key: 409
    from services.store import JobStore, hash_idempotency_key

    assert JobStore(service_settings).claim_idempotency("retrier", hash_idempotency_key("k-2")) is None
    busy = client.post("/v1/jobs", json=body, headers={"Idempotency-Key": "k-2"})
    assert busy.status_code == 409 and busy.json()["error"]["code"] == "idempotency_in_flight"
    # a refused request frees its key: the corrected retry goes through
    bad = client.post("/v1/jobs", json={**body, "params": {"stride": 0}}, headers={"Idempotency-Key": "k-3"})
    assert bad.status_code == 422
    good = client.post("/v1/jobs", json=body, headers={"Idempotency-Key": "k-3"})
    assert good.status_code == 202


def test_upload_replay_with_the_same_key_returns_the_same_job(api, service_settings, tmp_path):
    client = api.client(tenant="upload-retrier")
    archive = sequence_zip(tmp_path, frames=4)
    first = _upload(client, archive, {"outputs": {"mcap": False}}, headers={"Idempotency-Key": "u-1"})
    again = _upload(client, archive, {"outputs": {"mcap": False}}, headers={"Idempotency-Key": "u-1"})
    assert first.status_code == again.status_code == 202
    assert again.json()["id"] == first.json()["id"]
    (tmp_path / "other").mkdir()
    changed = sequence_zip(tmp_path / "other", frames=5)
    different = _upload(client, changed, {"outputs": {"mcap": False}}, headers={"Idempotency-Key": "u-1"})
    assert different.status_code == 422
    # the replayed upload was not kept anywhere
    uploads = service_settings.resolved_data_dir / "uploads"
    assert not uploads.exists() or not any(uploads.iterdir())


def test_list_filters_by_status_and_pages(api, thread_worker, input_root):
    client = api.client(tenant="lister")
    folder = folder_sequence(input_root / "list-seq", frames=4)
    ids = [client.post("/v1/jobs", json={"input_uri": str(folder), "params": SMALL}).json()["id"] for _ in range(3)]
    for job_id in ids:
        assert wait_job(client, job_id)["status"] == "succeeded"
    page = client.get("/v1/jobs", params={"status": "succeeded", "limit": 2}).json()
    assert page["total"] == 3 and len(page["items"]) == 2 and page["next_cursor"] == "2"
    rest = client.get("/v1/jobs", params={"status": "succeeded", "limit": 2, "cursor": page["next_cursor"]}).json()
    assert len(rest["items"]) == 1 and rest["next_cursor"] is None
    listed = [j["id"] for j in page["items"] + rest["items"]]
    assert listed == ids[::-1]  # newest first
    assert client.get("/v1/jobs", params={"status": "failed"}).json()["total"] == 0
    assert client.get("/v1/jobs", params={"status": "bogus"}).status_code == 422
    assert client.get("/v1/jobs", params={"cursor": "abc"}).status_code == 422
    assert client.get("/v1/jobs", params={"cursor": "\u00b9"}).status_code == 422  # a digit to isdigit(), not to int()


def test_cancel_a_running_job_then_cancel_again_is_409(api, thread_worker, service_settings, long_folder):
    client = api.client(tenant="canceller")
    job = client.post("/v1/jobs", json={"input_uri": str(long_folder), "params": SMALL}).json()
    wait_record(service_settings.resolved_data_dir, job["id"],
                lambda r: r["status"] == "running" and r["progress"]["stage"] == "classical")
    response = client.post(f"/v1/jobs/{job['id']}/cancel")
    assert response.status_code == 202 and response.json()["cancel_requested"] is True
    final = wait_job(client, job["id"])
    assert final["status"] == "cancelled" and final["artifacts"] == [] and final["finished_at"]
    job_dir = service_settings.resolved_data_dir / "jobs" / job["id"]
    assert not (job_dir / "runs").exists() or not any((job_dir / "runs").iterdir())
    again = client.post(f"/v1/jobs/{job['id']}/cancel")
    assert again.status_code == 409 and again.json()["error"]["code"] == "job_finished"


def test_cancel_a_queued_job_and_a_succeeded_job(api, isolated_settings, input_root, thread_worker):
    # no worker consumes isolated_settings' queue (its own Redis db): the job stays queued
    queued_api = type(api)(isolated_settings)
    try:
        client = queued_api.client()
        folder = folder_sequence(isolated_settings.input_roots[0] / "q", frames=4)
        job = client.post("/v1/jobs", json={"input_uri": str(folder)}).json()
        assert job["status"] == "queued"
        cancelled = client.post(f"/v1/jobs/{job['id']}/cancel")
        assert cancelled.status_code == 202 and cancelled.json()["status"] == "cancelled"
        assert client.get(f"/v1/jobs/{job['id']}").json()["status"] == "cancelled"
        assert client.post(f"/v1/jobs/{job['id']}/cancel").status_code == 409
    finally:
        queued_api.close()
    # and a finished job cannot be cancelled
    owner = api.client(tenant="finisher")
    folder = folder_sequence(input_root / "finish-seq", frames=4)
    done = wait_job(owner, owner.post("/v1/jobs", json={"input_uri": str(folder), "params": SMALL}).json()["id"])
    assert done["status"] == "succeeded"
    refused = owner.post(f"/v1/jobs/{done['id']}/cancel")
    assert refused.status_code == 409
    assert owner.get(f"/v1/jobs/{done['id']}").json()["status"] == "succeeded"


def test_restarting_the_api_during_a_job_keeps_its_status(api, thread_worker, service_settings, long_folder):
    token = api.token("restarter")
    first = api.client(token=token)
    job = first.post("/v1/jobs", json={"input_uri": str(long_folder), "params": SMALL}).json()
    wait_record(service_settings.resolved_data_dir, job["id"], lambda r: r["status"] == "running")
    first.__exit__(None, None, None)  # the API process goes away mid-job
    second = api.client(token=token)  # a new API process on the same data dir and Redis
    seen = second.get(f"/v1/jobs/{job['id']}").json()
    assert seen["status"] in ("running", "succeeded")
    assert [j["id"] for j in second.get("/v1/jobs").json()["items"]] == [job["id"]]
    final = wait_job(second, job["id"])
    assert final["status"] == "succeeded" and final["summary"]["frames"] == 500 and final["attempts"] == 1


def test_metrics_and_readiness(api, thread_worker, input_root):
    client = api.client(tenant="metrics-reader")
    before = client.get("/metrics").text
    folder = folder_sequence(input_root / "metrics-seq", frames=4)
    job = wait_job(client, client.post("/v1/jobs", json={"input_uri": str(folder), "params": SMALL}).json()["id"])
    assert job["status"] == "succeeded"
    text = client.get("/metrics").text

    def value(body: str, name: str) -> float:
        return float(next(line.split()[-1] for line in body.splitlines() if line.startswith(name + " ")
                          or line.startswith(name + "{")))

    assert value(text, 'tgvo_jobs_finished_total{status="succeeded"}') >= \
        value(before, 'tgvo_jobs_finished_total{status="succeeded"}') + 1
    assert value(text, "tgvo_frames_processed_total") >= value(before, "tgvo_frames_processed_total") + 4
    assert value(text, "tgvo_job_duration_seconds_count") >= 1
    assert value(text, "tgvo_workers_alive") >= 1
    assert "tgvo_queue_depth" in text and 'tgvo_job_duration_seconds_bucket{le="+Inf"}' in text
    assert client.get("/healthz").json() == {"status": "ok"}
    ready = client.get("/readyz")
    assert ready.status_code == 200 and ready.json()["workers"] >= 1


def test_readiness_fails_without_a_worker_or_without_redis(api, isolated_settings):
    factory = type(api)(isolated_settings)
    try:
        no_worker = factory.client()
        response = no_worker.get("/readyz")
        assert response.status_code == 503 and response.json()["redis"] is True and response.json()["workers"] == 0
        no_redis = factory.client(redis_url="redis://127.0.0.1:1/0", readiness_timeout_s=0.2)
        down = no_redis.get("/readyz")
        assert down.status_code == 503 and down.json()["redis"] is False
        assert no_redis.get("/v1/jobs").status_code == 503
        assert no_redis.get("/healthz").status_code == 200
    finally:
        factory.close()


def test_the_api_never_imports_torch_cv2_numpy_or_the_worker_tasks(service_settings):
    code = textwrap.dedent(f"""
        import sys
        from services.settings import Settings
        from services.api.app import create_app
        app = create_app(Settings(data_dir={str(service_settings.resolved_data_dir)!r}))
        app.openapi()
        heavy = [m for m in ("torch", "cv2", "numpy", "matplotlib", "mcap", "services.worker.tasks",
                             "services.worker.pipeline", "model.sequence") if m in sys.modules]
        print(",".join(heavy))
    """)
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == ""
