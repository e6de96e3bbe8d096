"""What every request handler shares: settings, the job store, the token table and the Celery sender."""

from __future__ import annotations

from dataclasses import dataclass

from fastapi import Request

from services.settings import Settings
from services.store import JobStore
from services.tokens import TokenStore
from services.worker.celery_app import TgvoCelery


@dataclass
class ApiState:
    """The API process's long-lived objects (one per app)."""

    settings: Settings
    store: JobStore
    tokens: TokenStore
    celery: TgvoCelery


def get_state(request: Request) -> ApiState:
    """FastAPI dependency: the app's :class:`ApiState`."""
    return request.app.state.tgvo
