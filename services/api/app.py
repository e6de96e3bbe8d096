"""The FastAPI application factory: ``create_app(settings)``.

The API validates, stores and queues; it never imports torch, OpenCV, numpy or the worker's task module
(tasks are sent by name), so its image stays slim. Run it with ``tgvo serve`` or
``uvicorn --factory services.api.app:create_app_from_env``.
"""

from __future__ import annotations

import logging

from fastapi import FastAPI
from fastapi.openapi.utils import get_openapi
from pydantic.json_schema import models_json_schema

from api_schemas.batches import BatchFromUris
from api_schemas.jobs import JobFromUri
from services.api import batches, jobs, system
from services.api.errors import install_error_handlers
from services.api.state import ApiState
from services.settings import Settings, get_settings
from services.store import JobStore
from services.tokens import TokenStore
from services.worker.celery_app import TASK_NAME, create_celery_app

log = logging.getLogger(__name__)

API_VERSION = "1"


def create_app(settings: Settings | None = None) -> FastAPI:
    """A new API app bound to ``settings`` (default: from the environment)."""
    settings = settings or get_settings()
    app = FastAPI(title="tgvo", version=API_VERSION, separate_input_output_schemas=False,
                  description="Stereo visual odometry as a service: submit stereo logs, get trajectories "
                              "and evaluation reports.")
    celery = create_celery_app(settings, with_tasks=False)

    def requeue(job_id: str) -> None:
        celery.send_task(TASK_NAME, args=[job_id], task_id=job_id, queue=settings.queue)

    store = JobStore(settings, requeue=requeue)
    app.state.tgvo = ApiState(settings=settings, store=store, tokens=TokenStore(settings.resolved_data_dir),
                              celery=celery)
    install_error_handlers(app)
    app.include_router(jobs.router)
    app.include_router(batches.router)
    app.include_router(system.router)

    def openapi() -> dict:
        if app.openapi_schema is None:
            schema = get_openapi(title=app.title, version=app.version, description=app.description,
                                 routes=app.routes)
            # request bodies parsed by hand (streamed uploads) are declared in openapi_extra; add their models
            _, extra = models_json_schema([(JobFromUri, "validation"), (BatchFromUris, "validation")],
                                          ref_template="#/components/schemas/{model}")
            components = schema.setdefault("components", {}).setdefault("schemas", {})
            for name, model_schema in extra.get("$defs", {}).items():
                components.setdefault(name, model_schema)
            app.openapi_schema = schema
        return app.openapi_schema

    app.openapi = openapi  # type: ignore[method-assign]
    return app


def create_app_from_env() -> FastAPI:
    """``uvicorn --factory`` entry point: settings from ``TGVO_*``."""
    return create_app(get_settings())
