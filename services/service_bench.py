"""``tgvo bench service``: what the service itself costs, on this machine.

Everything runs against a real embedded service (private Redis, ``python -m services.worker``, uvicorn):

* ``overhead_s``: per small job, (finished - created) - the pipeline's own ``processing_s`` — queueing,
  record writes, the artifact swap, result bookkeeping — median and p90 over sequential jobs, plus the
  queue wait (created -> started) and what a polling client sees;
* ``jobs_per_min``: ``jobs`` small jobs submitted at once, first creation to last finish, with 1 and with
  2 worker processes;
* ``upload``: MB/s of a streamed multipart upload through the API to the data volume, against writing
  the same bytes to the same disk directly (``ratio_vs_local_disk``).

The small job is a 4-frame synthetic sequence at 64x208 on the classical estimator, trajectories and
report.json only, read through ``input_uri`` so no upload is in its timing.
"""

from __future__ import annotations

import os
import platform
import shutil
import statistics
import tempfile
import time
from collections.abc import Callable
from datetime import datetime
from pathlib import Path
from typing import Any

SMALL_JOB_PARAMS = {"estimator": "classical", "outputs": {"mcap": False, "html": False, "plots": False}}


def _ts(value: str) -> float:
    return datetime.fromisoformat(value.replace("Z", "+00:00")).timestamp()


def _percentile(values: list[float], q: float) -> float:
    ordered = sorted(values)
    return ordered[min(int(round(q * (len(ordered) - 1))), len(ordered) - 1)]


def _make_small_input(folder: Path) -> Path:
    from model.data.folder import write_folder_sequence
    from model.synthetic import make_sequence

    return write_folder_sequence(make_sequence(preset="kitti-like", frames=4, seed=3, size=(64, 208)), folder)


def _wait_all(client: Any, ids: list[str], timeout_s: float) -> list[dict]:
    deadline = time.monotonic() + timeout_s
    pending = set(ids)
    done: dict[str, dict] = {}
    while pending:
        for job_id in list(pending):
            job = client.job(job_id)
            if job["status"] in ("succeeded", "failed", "cancelled"):
                done[job_id] = job
                pending.discard(job_id)
        if pending:
            if time.monotonic() > deadline:
                raise TimeoutError(f"{len(pending)} jobs unfinished after {timeout_s:g} s")
            time.sleep(0.05)
    return [done[i] for i in ids]


def _throughput(client: Any, uri: str, jobs: int) -> dict:
    ids = [client.submit_uri(uri, SMALL_JOB_PARAMS)["id"] for _ in range(jobs)]
    results = _wait_all(client, ids, timeout_s=600)
    failed = [r for r in results if r["status"] != "succeeded"]
    if failed:
        raise RuntimeError(f"{len(failed)} benchmark jobs did not succeed: {failed[0].get('error')}")
    first = min(_ts(r["created_at"]) for r in results)
    last = max(_ts(r["finished_at"]) for r in results)
    return {"jobs": jobs, "elapsed_s": round(last - first, 3), "jobs_per_min": round(jobs / (last - first) * 60, 1)}


def _upload(client: Any, scratch: Path, mib: int) -> dict:
    from services.api.inputs import MCAP_MAGIC

    payload = MCAP_MAGIC + os.urandom(mib * 1024 * 1024 - len(MCAP_MAGIC))
    local = scratch / "local-write.bin"
    started = time.perf_counter()
    with open(local, "wb") as fh:
        fh.write(payload)
        fh.flush()
        os.fsync(fh.fileno())
    local_s = time.perf_counter() - started
    local.unlink()
    upload = scratch / "upload.mcap"
    upload.write_bytes(payload)
    started = time.perf_counter()
    job = client.submit_file(upload, {"estimator": "classical"})
    upload_s = time.perf_counter() - started
    try:
        client.cancel(job["id"])  # random bytes behind an MCAP magic: nothing to run
    except Exception:
        pass
    upload.unlink()
    mb = len(payload) / 1e6
    return {"bytes": len(payload), "upload_mb_per_s": round(mb / upload_s, 1), "local_disk_mb_per_s": round(mb / local_s, 1),
            "ratio_vs_local_disk": round(local_s / upload_s, 3)}


def run_service_bench(*, jobs: int = 20, overhead_jobs: int = 8, upload_mib: int = 64,
                      say: Callable[[str], None] = print) -> dict:
    """Measure the figures in the module docstring; returns them as a JSON-ready dict."""
    from services.client import ServiceClient
    from services.embedded import EmbeddedService, free_port
    from services.settings import get_settings

    scratch = Path(tempfile.mkdtemp(prefix="tgvo-bench-service-"))
    inputs = scratch / "inputs"
    say("rendering the small job's input")
    folder = _make_small_input(inputs / "small")
    figures: dict[str, Any] = {
        "machine": {"cpus": os.cpu_count(), "python": platform.python_version(), "platform": platform.platform()},
        "small_job": {"frames": 4, "size": [64, 208], **SMALL_JOB_PARAMS},
    }
    settings = get_settings(data_dir=scratch / "data", auth_enabled=False, input_roots=[inputs],
                            progress_interval_s=0.5, max_upload_bytes=(upload_mib + 1) * 1024 * 1024)
    uri = folder.as_uri()
    for workers in (1, 2):
        say(f"starting the embedded service with {workers} worker process(es)")
        service = EmbeddedService(settings.model_copy(update={"data_dir": scratch / f"data-{workers}"}),
                                  port=free_port(), workers=workers).start()
        try:
            with ServiceClient(service.url) as client:
                client.wait(client.submit_uri(uri, SMALL_JOB_PARAMS)["id"], poll_s=0.05, timeout_s=300)  # warm-up
                if workers == 1:
                    say(f"per-job overhead over {overhead_jobs} sequential jobs")
                    overhead, queue_wait, seen = [], [], []
                    for _ in range(overhead_jobs):
                        sent = time.perf_counter()
                        job = client.wait(client.submit_uri(uri, SMALL_JOB_PARAMS)["id"], poll_s=0.01, timeout_s=300)
                        seen.append(time.perf_counter() - sent)
                        if job["status"] != "succeeded":
                            raise RuntimeError(f"benchmark job failed: {job.get('error')}")
                        total = _ts(job["finished_at"]) - _ts(job["created_at"])
                        overhead.append(total - job["summary"]["processing_s"])
                        queue_wait.append(_ts(job["started_at"]) - _ts(job["created_at"]))
                    figures["overhead_s"] = {
                        "median": round(statistics.median(overhead), 4), "p90": round(_percentile(overhead, 0.9), 4),
                        "queue_wait_median": round(statistics.median(queue_wait), 4),
                        "client_seen_median": round(statistics.median(seen), 4),
                        "jobs": overhead_jobs,
                    }
                    say(f"upload of {upload_mib} MiB")
                    figures["upload"] = _upload(client, scratch, upload_mib)
                say(f"throughput: {jobs} jobs at once on {workers} worker process(es)")
                figures[f"workers_{workers}"] = _throughput(client, uri, jobs)
        finally:
            service.stop()
    figures["jobs_per_min"] = {"1_worker": figures["workers_1"]["jobs_per_min"],
                               "2_workers": figures["workers_2"]["jobs_per_min"]}
    shutil.rmtree(scratch, ignore_errors=True)
    return figures
