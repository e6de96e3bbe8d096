"""The Celery worker: real workers (threads and ``kill -9``-able subprocesses) on a real Redis."""

from __future__ import annotations

import logging

import pytest

from api_schemas.jobs import JobInput, JobParams, JobReport
from model.trajectory import read_kitti
from services.store import JobRecord, JobStore, new_id, utc_now
from services.worker.tasks import make_checkpoint_resolver, run_job
from tests.service_helpers import wait_job, wait_record
from tests.service_inputs import folder_sequence

NO_MCAP = {"outputs": {"mcap": False}}


@pytest.fixture
def fast_recovery(isolated_settings):
    """Isolated settings whose leases expire fast, so a killed worker's job is picked up in seconds."""
    return isolated_settings.model_copy(update={"job_lease_s": 1.5})


def _client(api, settings):
    factory = type(api)(settings)
    return factory, factory.client()


@pytest.mark.slow
def test_kill_9_during_a_job_then_a_new_worker_completes_it(api, fast_recovery, worker_processes):
    settings = fast_recovery
    folder = folder_sequence(settings.input_roots[0] / "long", frames=500, size=(96, 320), seed=9)
    factory, client = _client(api, settings)
    try:
        first = worker_processes.start(settings, pool="solo")
        job = client.post("/v1/jobs", json={"input_uri": str(folder), "params": NO_MCAP}).json()
        data_dir = settings.resolved_data_dir
        wait_record(data_dir, job["id"], lambda r: r["progress"]["stage"] == "classical" and r["progress"]["done"] > 0,
                    timeout=60)
        worker_processes.kill(first)  # kill -9, mid-estimation
        stuck = client.get(f"/v1/jobs/{job['id']}").json()
        assert stuck["status"] == "running" and stuck["attempts"] == 1
        first_attempt_dir = data_dir / "jobs" / job["id"] / "runs" / JobStore(settings).get(job["id"]).attempt_id
        assert first_attempt_dir.exists()  # the dead attempt's half-done staging folder

        worker_processes.start(settings, pool="solo")
        final = wait_job(client, job["id"], timeout=90)
        assert final["status"] == "succeeded", (final["error"], worker_processes.log(first))
        assert final["attempts"] == 2
        job_dir = data_dir / "jobs" / job["id"]
        runs = list((job_dir / "runs").iterdir())
        assert len(runs) == 1 and not first_attempt_dir.exists()
        files = sorted(p.name for p in (job_dir / "artifacts").iterdir())
        assert files == sorted(a["name"] for a in final["artifacts"])  # no duplicates, nothing missing
        assert not [p for p in job_dir.rglob("*") if p.name.startswith(".") or p.name.endswith(".tmp")]
        report = JobReport.model_validate_json((job_dir / "artifacts" / "report.json").read_text())
        assert report.summary.frames == 500
        assert len(read_kitti(job_dir / "artifacts" / "trajectory.kitti.txt")) == 500
    finally:
        factory.close()


def test_a_cancelled_queued_job_is_skipped_when_a_worker_arrives(api, isolated_settings, worker_processes):
    settings = isolated_settings
    folder = folder_sequence(settings.input_roots[0] / "short", frames=4)
    factory, client = _client(api, settings)
    try:
        doomed = client.post("/v1/jobs", json={"input_uri": str(folder), "params": NO_MCAP}).json()
        assert client.post(f"/v1/jobs/{doomed['id']}/cancel").json()["status"] == "cancelled"
        later = client.post("/v1/jobs", json={"input_uri": str(folder), "params": NO_MCAP}).json()
        worker_processes.start(settings, pool="solo")
        assert wait_job(client, later["id"], timeout=90)["status"] == "succeeded"
        record = client.get(f"/v1/jobs/{doomed['id']}").json()
        assert record["status"] == "cancelled" and record["attempts"] == 0 and record["artifacts"] == []
    finally:
        factory.close()


def test_failed_jobs_say_why(api, thread_worker, input_root):
    client = api.client(tenant="failer")
    broken = folder_sequence(input_root / "no-right", frames=4)
    for png in (broken / "right").iterdir():
        png.unlink()
    (broken / "right").rmdir()
    good = folder_sequence(input_root / "fail-good", frames=4)
    cases = {
        "input": ({"input_uri": str(broken), "params": NO_MCAP}, None),
        "checkpoint": ({"input_uri": str(good), "params": {"estimator": "learned", "checkpoint": "mine"}},
                       "unknown_checkpoint"),
        "time": ({"input_uri": str(good), "params": {**NO_MCAP, "time_limit_s": 1e-6}}, "time_limit"),
    }
    for name, (body, code) in cases.items():
        job = wait_job(client, client.post("/v1/jobs", json=body).json()["id"])
        assert job["status"] == "failed", name
        assert job["error"]["code"] != "internal_error" and job["error"]["message"], name
        if code is not None:
            assert job["error"]["code"] == code, job["error"]
        assert job["artifacts"] == [] and job["finished_at"] is not None


def _queued_record(store: JobStore, input_path, params: dict | None = None) -> JobRecord:
    record = JobRecord(id=new_id(), status="queued", created_at=utc_now(), params=JobParams(**(params or NO_MCAP)),
                       input=JobInput(kind="uri", name=str(input_path)), tenant="direct", input_path=str(input_path))
    store.create(record)
    return record


def test_an_unexpected_exception_is_an_internal_error_with_the_traceback_logged(isolated_settings, monkeypatch,
                                                                                 caplog):
    import services.worker.pipeline as pipeline

    def exploding_pipeline(*args, **kwargs):
        raise ZeroDivisionError("division by zero in the estimator")

    monkeypatch.setattr(pipeline, "run_pipeline", exploding_pipeline)
    store = JobStore(isolated_settings)
    record = _queued_record(store, isolated_settings.input_roots[0])
    with caplog.at_level(logging.ERROR, logger="services.worker.tasks"):
        assert run_job(store, record.id) == "failed"
    after = store.get(record.id)
    assert after.error.code == "internal_error" and "ZeroDivisionError" in after.error.message
    assert "Traceback" not in after.error.message
    assert any(r.exc_info and r.exc_info[0] is ZeroDivisionError for r in caplog.records)


def test_redelivery_is_harmless(isolated_settings):
    store = JobStore(isolated_settings)
    folder = folder_sequence(isolated_settings.input_roots[0] / "again", frames=4)
    record = _queued_record(store, folder)
    # a second delivery while a live attempt holds the lease waits instead of running twice
    assert store.acquire_lease(record.id, "someone-else")
    assert run_job(store, record.id) == "lease_held"
    assert store.get(record.id).status == "queued" and store.get(record.id).attempts == 0
    store.release_lease(record.id, "someone-else")
    assert run_job(store, record.id) == "succeeded"
    done = store.get(record.id)
    stamps = {p.name: p.stat().st_mtime_ns for p in store.artifacts_dir(record.id).iterdir()}
    # the broker delivers the finished job once more: nothing changes
    assert run_job(store, record.id) == "skipped"
    assert store.get(record.id) == done
    assert {p.name: p.stat().st_mtime_ns for p in store.artifacts_dir(record.id).iterdir()} == stamps
    assert run_job(store, "f" * 32) == "skipped"  # a task for a job without a record


def test_checkpoint_names_resolve_inside_the_tenants_folder(isolated_settings):
    from model.errors import InputError

    root = isolated_settings.resolved_data_dir / "checkpoints"
    (root / "acme").mkdir(parents=True)
    (root / "acme" / "tuned.ckpt").write_bytes(b"weights")
    resolve = make_checkpoint_resolver(isolated_settings, "acme")
    assert resolve("tuned") == root / "acme" / "tuned.ckpt" == resolve("tuned.ckpt")
    for name in ("../acme/tuned", "/etc/passwd", "other", ""):
        with pytest.raises(InputError):
            resolve(name)
    with pytest.raises(InputError):
        make_checkpoint_resolver(isolated_settings, "intruder")("tuned")
