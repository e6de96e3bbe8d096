"""The Celery application, built from :class:`~services.settings.Settings`.

The API builds it too (``with_tasks=False``) to send ``tgvo.run_job`` by name and to revoke queued jobs; it
never imports the task module (which pulls in the pipeline, numpy, OpenCV and torch). Workers build it with
``with_tasks=True``.

Settings that keep long jobs safe (see NOTES.md, Celery + Redis):

* ``task_acks_late`` + ``task_reject_on_worker_lost``: a job is acknowledged only when it finished, so a
  killed worker's job is delivered again (the task is idempotent: staging folder per attempt, atomic swap);
* ``worker_prefetch_multiplier = 1``: a busy worker does not hoard queued jobs;
* ``visibility_timeout`` above the job time limit in broker and result-backend transport options, or Redis
  hands a long job to a second worker while the first still runs it;
* a heartbeat bootstep writes the worker's name into Redis every few seconds (``/readyz``) and re-sends
  jobs whose worker was killed, so they resume in seconds rather than after the visibility timeout.
"""

from __future__ import annotations

import logging
import os
import socket
import threading
import time

from celery import Celery, bootsteps

from services.settings import Settings

log = logging.getLogger(__name__)

TASK_NAME = "tgvo.run_job"


class TgvoCelery(Celery):
    """A Celery app that carries the tgvo settings it was built from (``app.tgvo_settings``)."""

    tgvo_settings: Settings


class WorkerHeartbeat(bootsteps.StartStopStep):
    """Writes ``tgvo:workers[<hostname>] = now`` every ``worker_heartbeat_s`` while the worker runs, and every
    ``job_lease_s`` sends again the running jobs whose worker died (see ``JobStore.orphaned_jobs``)."""

    def __init__(self, worker, **kwargs):  # noqa: ANN001 - celery's bootstep signature
        super().__init__(worker, **kwargs)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def start(self, worker) -> None:  # noqa: ANN001
        from services.store import JobStore  # redis client only; no heavy imports

        settings: Settings = worker.app.tgvo_settings
        app = worker.app

        def send(job_id: str) -> None:
            app.send_task(TASK_NAME, args=[job_id], task_id=job_id, queue=settings.queue)

        store = JobStore(settings, requeue=send)
        name = worker.hostname
        info = {"pid": os.getpid(), "host": socket.gethostname(), "started": time.time(),
                "concurrency": worker.concurrency}

        def beat() -> None:
            next_sweep = 0.0
            while not self._stop.is_set():
                try:
                    store.beat_worker(name, info)
                    if time.monotonic() >= next_sweep:
                        next_sweep = time.monotonic() + settings.job_lease_s
                        store.ensure_indexes()
                        for job_id in store.orphaned_jobs():
                            log.warning("job %s lost its worker; sending it again", job_id)
                            send(job_id)
                except Exception:  # Redis away for a moment: keep trying
                    log.warning("worker heartbeat failed", exc_info=True)
                self._stop.wait(settings.worker_heartbeat_s)
            try:
                store.remove_worker(name)
            except Exception:
                log.warning("could not deregister worker %s", name, exc_info=True)

        self._thread = threading.Thread(target=beat, name="tgvo-heartbeat", daemon=True)
        self._thread.start()

    def stop(self, worker) -> None:  # noqa: ANN001
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5)

    terminate = stop  # a cold shutdown stops the heartbeat too


def create_celery_app(settings: Settings, *, with_tasks: bool = False) -> TgvoCelery:
    """A Celery app on ``settings.redis_url``; ``with_tasks`` registers ``tgvo.run_job`` (workers only)."""
    visibility = settings.effective_visibility_timeout_s
    transport = {
        "visibility_timeout": visibility,
        "unacked_restore_interval": settings.broker_restore_interval_s,
        "unacked_restore_throttle": 1,
    }
    app = TgvoCelery("tgvo", broker=settings.redis_url, backend=settings.redis_url, set_as_current=False)
    app.tgvo_settings = settings
    app.conf.update(
        task_acks_late=True,
        task_reject_on_worker_lost=True,
        worker_prefetch_multiplier=1,
        task_default_queue=settings.queue,
        task_routes={TASK_NAME: {"queue": settings.queue}},
        task_serializer="json",
        result_serializer="json",
        accept_content=["json"],
        task_ignore_result=True,
        result_expires=24 * 3600,
        broker_transport_options=transport,
        result_backend_transport_options={"visibility_timeout": visibility},
        broker_connection_retry_on_startup=True,
        # our own deadline (should_cancel) fails the job at job_time_limit_s; these are the backstops
        task_soft_time_limit=settings.job_time_limit_s + 30,
        task_time_limit=settings.job_time_limit_s + 90,
        worker_send_task_events=False,
        task_send_sent_event=False,
        worker_hijack_root_logger=False,
        worker_redirect_stdouts=False,
    )
    app.steps["worker"].add(WorkerHeartbeat)
    if with_tasks:
        from services.worker.tasks import register_tasks

        register_tasks(app)
    return app
