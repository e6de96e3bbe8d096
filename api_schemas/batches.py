"""Batches: many inputs run with the same parameters, followed as one.

``POST /v1/batches`` creates one job per input (every job carries the batch's id); ``GET /v1/batches/{id}``
counts the jobs per status and tabulates each job's headline metrics, so a fleet of logs can be compared
in one answer; ``GET /v1/batches`` lists a tenant's batches, newest first, with their counts.
"""

from __future__ import annotations

from datetime import datetime
from typing import Annotated

from pydantic import BaseModel, ConfigDict, Field, StringConstraints

from api_schemas.jobs import ErrorInfo, JobParams, JobStatus


class BatchFromUris(BaseModel):
    """``POST /v1/batches`` with a JSON body: inputs already on shared storage (under an allowed root)."""

    model_config = ConfigDict(extra="forbid")

    input_uris: list[Annotated[str, StringConstraints(min_length=1, max_length=4096)]] = Field(
        min_length=1, max_length=1000, description="file:// URIs or absolute paths, one job each")
    params: JobParams = Field(default_factory=JobParams, description="shared by every job of the batch")


class BatchJobRow(BaseModel):
    """One line of a batch's table: a job and its headline numbers (null until it succeeded)."""

    job_id: str
    input: str = Field(description="the input's file name or URI")
    status: JobStatus
    error: ErrorInfo | None = None
    frames: int | None = Field(None, description="stereo frames processed")
    path_length_m: float | None = Field(None, description="estimated path length (primary estimator), metres")
    gt_path_length_m: float | None = Field(None, description="ground-truth path length, metres")
    processing_s: float | None = Field(None, description="pipeline wall-clock time, seconds")
    t_err_pct: float | None = Field(None, description="KITTI translation error of the primary estimator, percent")
    r_err_deg_per_100m: float | None = Field(None, description="KITTI rotation error of the primary estimator")
    ate_rmse_m: float | None = Field(None, description="absolute trajectory error of the primary estimator, metres")


class Batch(BaseModel):
    """A batch as the API shows it. ``counts`` has every status as a key (zero included)."""

    id: str
    tenant: str
    created_at: datetime
    params: JobParams
    job_ids: list[str]
    counts: dict[str, int] = Field(description="jobs per status: queued, running, succeeded, failed, cancelled")
    finished: bool = Field(description="true when every job reached succeeded, failed or cancelled")
    jobs: list[BatchJobRow] = Field(description="one row per job, in submission order")


class BatchSummary(BaseModel):
    """A batch in a listing: its jobs counted per status, without the per-job table."""

    id: str
    created_at: datetime
    jobs: int = Field(ge=0, description="jobs in the batch")
    counts: dict[str, int] = Field(description="jobs per status: queued, running, succeeded, failed, cancelled")
    finished: bool = Field(description="true when every job reached succeeded, failed or cancelled")


class BatchList(BaseModel):
    """One page of a tenant's batches, newest first."""

    items: list[BatchSummary]
    total: int = Field(ge=0, description="the tenant's batches")
    next_cursor: str | None = Field(None, description="pass as ?cursor= for the next page; null on the last")
