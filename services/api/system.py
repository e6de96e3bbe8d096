"""Operational endpoints: ``/healthz`` (process up), ``/readyz`` (Redis and a worker), ``/metrics``.

``/metrics`` is Prometheus text format 0.0.4: jobs by status, queue depth, live workers, finished jobs,
frames processed and a histogram of job run times (started -> finished), all from the store's counters.
None of these need a token (scrapers and orchestrators call them).
"""

from __future__ import annotations

import redis
from fastapi import APIRouter, Depends
from fastapi.responses import JSONResponse, PlainTextResponse

from api_schemas.jobs import JOB_STATUSES, TERMINAL_STATUSES
from services.api.state import ApiState, get_state
from services.store import DURATION_BUCKETS_S

router = APIRouter(tags=["system"])


@router.get("/healthz", summary="Liveness: the API process answers")
def healthz() -> dict:
    return {"status": "ok"}


@router.get("/readyz", summary="Readiness: Redis reachable and at least one worker alive",
            responses={503: {"description": "not ready"}})
def readyz(state: ApiState = Depends(get_state)) -> JSONResponse:
    settings = state.settings
    client = redis.Redis.from_url(settings.redis_url, socket_timeout=settings.readiness_timeout_s,
                                  socket_connect_timeout=settings.readiness_timeout_s)
    checks: dict = {"redis": False, "workers": 0}
    try:
        checks["redis"] = bool(client.ping())
        checks["workers"] = len(state.store.alive_workers())
    except redis.exceptions.RedisError as exc:
        checks["redis_error"] = type(exc).__name__
    finally:
        client.close()
    ready = checks["redis"] and checks["workers"] > 0
    return JSONResponse({"status": "ready" if ready else "not_ready", **checks}, status_code=200 if ready else 503)


def render_metrics(state: ApiState) -> str:
    """The Prometheus exposition text."""
    store = state.store
    by_status = store.count_by_status()
    counters = store.metric_counters()
    lines = ["# HELP tgvo_jobs Jobs in the store by status.", "# TYPE tgvo_jobs gauge"]
    lines += [f'tgvo_jobs{{status="{s}"}} {by_status.get(s, 0)}' for s in JOB_STATUSES]
    lines += ["# HELP tgvo_queue_depth Jobs waiting in the broker queue.", "# TYPE tgvo_queue_depth gauge",
              f"tgvo_queue_depth {store.queue_depth()}",
              "# HELP tgvo_workers_alive Workers with a recent heartbeat.", "# TYPE tgvo_workers_alive gauge",
              f"tgvo_workers_alive {len(store.alive_workers())}",
              "# HELP tgvo_jobs_finished_total Jobs that reached a final status.",
              "# TYPE tgvo_jobs_finished_total counter"]
    lines += [f'tgvo_jobs_finished_total{{status="{s}"}} {int(counters.get("finished:" + s, 0))}'
              for s in TERMINAL_STATUSES]
    lines += ["# HELP tgvo_frames_processed_total Stereo frames processed by succeeded jobs.",
              "# TYPE tgvo_frames_processed_total counter",
              f"tgvo_frames_processed_total {int(counters.get('frames_total', 0))}",
              "# HELP tgvo_job_duration_seconds Run time of finished jobs (latest attempt start to finish).",
              "# TYPE tgvo_job_duration_seconds histogram"]
    for bound in DURATION_BUCKETS_S:
        lines.append(f'tgvo_job_duration_seconds_bucket{{le="{bound:g}"}} {int(counters.get(f"duration_le:{bound:g}", 0))}')
    count = int(counters.get("duration_count", 0))
    lines += [f'tgvo_job_duration_seconds_bucket{{le="+Inf"}} {count}',
              f"tgvo_job_duration_seconds_sum {counters.get('duration_sum', 0.0):.6f}",
              f"tgvo_job_duration_seconds_count {count}"]
    return "\n".join(lines) + "\n"


@router.get("/metrics", response_class=PlainTextResponse, summary="Prometheus metrics")
def metrics(state: ApiState = Depends(get_state)) -> PlainTextResponse:
    return PlainTextResponse(render_metrics(state), media_type="text/plain; version=0.0.4")
