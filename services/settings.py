"""Service settings, read from ``TGVO_*`` environment variables (and keyword overrides).

Nothing is read at import time: call :func:`get_settings` where the settings are needed. The API, the
workers and the CLI of one deployment must agree on ``data_dir`` (shared storage) and ``redis_url``.
``input_roots`` takes a JSON list or paths separated by ``os.pathsep`` (``TGVO_INPUT_ROOTS=/data:/logs``).
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Annotated, Any

from pydantic import Field, field_validator, model_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

GIB = 1024**3


class Settings(BaseSettings):
    """Everything the service's processes need to agree on or may tune."""

    model_config = SettingsConfigDict(env_prefix="TGVO_", extra="ignore")

    data_dir: Path = Field(Path(".tgvo"), description="durable job records, uploads, artifacts, tokens")
    redis_url: str = Field("redis://127.0.0.1:6379/0", description="broker, job indexes, flags")
    queue: str = Field("tgvo", min_length=1, description="Celery queue the jobs go to")
    max_upload_bytes: int = Field(8 * GIB, ge=1, description="largest accepted upload (413 beyond)")
    max_params_bytes: int = Field(64 * 1024, ge=16, description="largest accepted params JSON")
    max_batch_jobs: int = Field(1000, ge=1, description="most jobs one batch may create")
    input_roots: Annotated[list[Path], NoDecode] = Field(
        default_factory=list, description="folders under which input_uri may point (403 elsewhere)")
    auth_enabled: bool = Field(True, description="require Authorization: Bearer <token>")
    public_tenant: str = Field("public", description="tenant of every request while auth is disabled")
    job_time_limit_s: float = Field(6 * 3600.0, gt=0, description="a job running longer fails")
    finetune_time_limit_s: float = Field(
        1800.0, gt=0, description="fine-tuning in a job stops after this long (finetune.time_limit_s may lower it, "
                                  "not raise it); the job then goes on with the steps done")
    visibility_timeout_s: float | None = Field(
        None, gt=0, description="broker redelivery delay of unacknowledged jobs; must exceed job_time_limit_s "
                                "(default: 1.25 x limit + 60 s)")
    broker_restore_interval_s: float = Field(
        30.0, gt=0, description="how often workers look for unacknowledged jobs past the visibility timeout")
    job_lease_s: float = Field(30.0, gt=0, description="a running attempt renews its lease this often x3; a "
                                                        "redelivered job waits for a stale lease to expire")
    progress_interval_s: float = Field(0.5, ge=0, description="least time between progress writes of a job")
    cancel_poll_s: float = Field(0.25, ge=0, description="least time between checks of a job's cancel flag")
    worker_heartbeat_s: float = Field(5.0, gt=0, description="workers announce themselves this often")
    readiness_timeout_s: float = Field(1.0, gt=0, description="Redis timeout of /readyz")
    idempotency_ttl_s: int = Field(24 * 3600, ge=1, description="how long an Idempotency-Key is remembered")
    log_level: str = Field("INFO")

    @field_validator("input_roots", mode="before")
    @classmethod
    def _split_roots(cls, value: Any) -> Any:
        if isinstance(value, str):
            text = value.strip()
            if not text:
                return []
            if text.startswith("["):
                return json.loads(text)
            return [part for part in text.split(os.pathsep) if part]
        return value

    @model_validator(mode="after")
    def _check_timeouts(self) -> "Settings":
        if self.visibility_timeout_s is not None and self.visibility_timeout_s <= self.job_time_limit_s:
            raise ValueError(
                f"visibility_timeout_s ({self.visibility_timeout_s}) must exceed job_time_limit_s "
                f"({self.job_time_limit_s}), or a long job is delivered twice")
        return self

    @property
    def effective_visibility_timeout_s(self) -> float:
        """The broker's visibility timeout: configured, or 1.25 x the job time limit + 60 s."""
        if self.visibility_timeout_s is not None:
            return self.visibility_timeout_s
        return self.job_time_limit_s * 1.25 + 60.0

    @property
    def resolved_data_dir(self) -> Path:
        """``data_dir`` as an absolute path."""
        return self.data_dir.expanduser().resolve()

    def to_env(self) -> dict[str, str]:
        """These settings as ``TGVO_*`` environment variables (to start a worker subprocess with them)."""
        env: dict[str, str] = {}
        for name, value in self.model_dump(mode="json").items():
            if value is None:
                continue
            if name == "data_dir":
                value = str(self.resolved_data_dir)
            env[f"TGVO_{name.upper()}"] = json.dumps(value) if isinstance(value, list) else str(value)
        return env


def get_settings(**overrides: Any) -> Settings:
    """Settings from the environment, with keyword overrides on top."""
    return Settings(**overrides)
