"""Job parameters: what a user asks a tgvo job to do.

`JobParams` is accepted by ``POST /v1/jobs`` (as the ``params`` JSON), by ``tgvo run`` and ``tgvo submit``,
and saved next to every job's artifacts as ``params.json``. Unknown fields are rejected so a typo is a
422, not a silently ignored option.
"""

from __future__ import annotations

from datetime import datetime
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from api_schemas.reports import EvaluationReport

EstimatorName = Literal["learned", "classical", "both"]
AlignmentMode = Literal["none", "scale", "scale_7dof", "6dof", "7dof"]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


class McapParams(_Strict):
    """How to read an MCAP log. Topics left empty are guessed, and the guess is reported."""

    left_topic: str | None = Field(None, description="left image topic, e.g. /stereo/left/image_rect")
    right_topic: str | None = Field(None, description="right image topic")
    left_info_topic: str | None = Field(None, description="left CameraInfo / CameraCalibration topic")
    right_info_topic: str | None = Field(None, description="right CameraInfo / CameraCalibration topic")
    ground_truth_topic: str | None = Field(
        None, description="PoseStamped / Odometry topic, or /tf; empty means guess, 'none' disables ground truth"
    )
    ground_truth_frames: tuple[str, str] | None = Field(
        None, description="(parent, child) frames to compose from /tf and /tf_static, e.g. ('map', 'base_link')"
    )
    pair_tolerance_s: float = Field(0.005, gt=0, le=1.0, description="max |stamp_left - stamp_right|, seconds")


class CalibrationOverride(_Strict):
    """A rectified stereo calibration that replaces whatever the input carries (pixels, metres)."""

    fx: float = Field(gt=0)
    fy: float = Field(gt=0)
    cx: float
    cy: float
    baseline_m: float = Field(gt=0, description="left to right optical centre distance, metres")
    width: int | None = Field(None, gt=0, description="image width, pixels; empty means the input's")
    height: int | None = Field(None, gt=0, description="image height, pixels; empty means the input's")

    @model_validator(mode="after")
    def _check_size(self) -> "CalibrationOverride":
        if (self.width is None) != (self.height is None):
            raise ValueError("give both width and height, or neither")
        return self


CHECKPOINT_NAME_PATTERN = r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,127}$"
"""What a tenant's checkpoint name may look like (the worker's resolver accepts the same names)."""


class FinetuneParams(_Strict):
    """Self-supervised fine-tuning on a fraction of the job's own frames before inference (learned only).

    The service keeps the adapted model as the job's ``finetuned.ckpt`` artifact and registers it as a
    checkpoint of the job's tenant, named ``save_as`` or ``job-<job id>``, which later jobs of that tenant
    (and only that tenant) can give as ``checkpoint``. A name already in use is replaced.
    """

    enabled: bool = False
    fraction: float = Field(0.2, gt=0, le=1.0, description="share of frames used, as evenly spread snippets")
    steps: int = Field(600, ge=1, le=100_000, description="optimiser steps, both stages together")
    depth_fraction: float = Field(
        2.0 / 3.0, ge=0.0, lt=1.0,
        description="share of the steps that adapt DepthNet alone to the rig (stereo losses) before the pose "
                    "network learns the new scale with DepthNet fixed; 0 trains all parts together")
    time_limit_s: float | None = Field(
        None, gt=0, description="stop fine-tuning after this many seconds (the service's own limit may be lower)")
    save_as: str | None = Field(
        None, max_length=128, pattern=CHECKPOINT_NAME_PATTERN,
        description="name of the adapted checkpoint among this tenant's checkpoints (default: job-<job id>)")

    @field_validator("save_as")
    @classmethod
    def _usable_name(cls, name: str | None) -> str | None:
        if name is None:
            return None
        stem = name[: -len(".ckpt")] if name.endswith(".ckpt") else name  # as the resolver reads a name
        if not stem or stem == "default" or ".." in stem:
            raise ValueError(f"{name!r} is not a usable checkpoint name ('default', '..' and '.ckpt' alone are "
                             "reserved)")
        return stem

    @model_validator(mode="after")
    def _name_needs_finetuning(self) -> "FinetuneParams":
        if self.save_as is not None and not self.enabled:
            raise ValueError("save_as names the fine-tuned checkpoint: it needs finetune.enabled")
        return self


class OutputParams(_Strict):
    """Which optional artifacts to write (trajectories and report.json are always written)."""

    mcap: bool = Field(True, description="trajectory.mcap for Foxglove")
    html: bool = Field(True, description="self-contained report.html")
    plots: bool = Field(True, description="PNG plots")
    depth: bool = Field(False, description="per-frame depth maps from DepthNet (learned only)")


class JobParams(_Strict):
    """Everything a job can be told. All fields have defaults: ``{}`` is a valid request."""

    estimator: EstimatorName = Field("classical", description="which estimator(s) to run")
    checkpoint: str = Field("default", min_length=1, max_length=200,
                            description="learned model: 'default', or the name of a checkpoint of this tenant")
    device: Literal["auto", "cpu", "cuda"] = "auto"
    sequence_id: str | None = Field(None, max_length=64, description="sequence to use in a KITTI layout with several")
    stride: int = Field(1, ge=1, le=1000, description="use every n-th stereo pair")
    start_s: float | None = Field(None, ge=0, description="time window start, seconds from the first frame")
    end_s: float | None = Field(None, gt=0, description="time window end, seconds from the first frame")
    max_frames: int | None = Field(None, ge=2, description="stop after this many stereo pairs")
    mcap: McapParams = Field(default_factory=McapParams)
    calibration: CalibrationOverride | None = None
    finetune: FinetuneParams = Field(default_factory=FinetuneParams)
    refine: bool | None = Field(
        None, description="learned estimator: refine each step's length by direct photometric alignment with "
                          "DepthNet's depth (needs a DepthNet that knows this rig's metric scale); default: on when "
                          "the job fine-tunes, off otherwise")
    outputs: OutputParams = Field(default_factory=OutputParams)
    alignment: AlignmentMode = Field("none", description="alignment used by the evaluation when ground truth exists")
    disagreement_threshold: float = Field(
        0.05, gt=0, description="estimator='both': flag frames whose relative motions differ by more than this (m)"
    )
    time_limit_s: float | None = Field(None, gt=0, description="fail the job after this many seconds")

    @model_validator(mode="after")
    def _check_window(self) -> "JobParams":
        if self.start_s is not None and self.end_s is not None and self.end_s <= self.start_s:
            raise ValueError(f"end_s ({self.end_s}) must be greater than start_s ({self.start_s})")
        if self.finetune.enabled and self.estimator == "classical":
            raise ValueError("finetune needs the learned estimator (estimator 'learned' or 'both')")
        if self.refine and self.estimator == "classical":
            raise ValueError("refine applies to the learned estimator (estimator 'learned' or 'both')")
        return self


# ---------------------------------------------------------------------------------------- results of one job


class DisagreementSummary(BaseModel):
    """How much two estimators disagree, per consecutive frame pair (estimator='both').

    For each pair of consecutive frames (t, t1) the two relative motions T_t_t1 (frame t1 -> frame t) are
    compared through inv(T_t_t1_a) @ T_t_t1_b; a pair is flagged when its translation exceeds threshold_m.
    """

    estimators: tuple[str, str] = Field(description="the two estimators compared (a, b)")
    threshold_m: float = Field(description="translation disagreement above which a pair is flagged, metres")
    n_pairs: int = Field(ge=0, description="consecutive frame pairs compared")
    n_flagged: int = Field(ge=0, description="pairs whose translation disagreement exceeds threshold_m")
    flagged_frames: list[int] = Field(default_factory=list, description="source index of the later frame of each flagged pair")
    mean_translation_m: float | None = Field(None, description="mean translation disagreement, metres (null: no pairs)")
    max_translation_m: float | None = Field(None, description="largest translation disagreement, metres")
    mean_rotation_deg: float | None = Field(None, description="mean rotation disagreement, degrees")
    max_rotation_deg: float | None = Field(None, description="largest rotation disagreement, degrees")


class FinetuneSummary(BaseModel):
    """What fine-tuning did in a job (the full detail is ``report.json``'s ``finetune``)."""

    checkpoint: str | None = Field(
        None, description="name a later job of this tenant gives as 'checkpoint' to use the adapted model")
    steps: int = Field(ge=0, description="steps asked for")
    steps_done: int = Field(ge=0, description="steps run (fewer when the time limit stopped it)")
    stopped_by: str = Field(description="'steps' or 'time_limit'")
    frames_used: int = Field(ge=0, description="frames fine-tuned on")
    snippets: int = Field(ge=0, description="evenly spread runs of consecutive frames those frames form")
    seconds: float = Field(ge=0, description="wall-clock time of fine-tuning, reading the frames included")
    loss_first: float | None = Field(None, description="mean training loss over the first steps of the pose stage")
    loss_last: float | None = Field(None, description="mean training loss over the last steps of the pose stage")


class JobSummary(BaseModel):
    """The headline numbers of a finished job (also the ``summary`` of ``report.json``)."""

    sequence: str = Field("", description="name of the input sequence (folder or log name)")
    frames: int = Field(ge=0, description="stereo frames processed (after stride, time window and max_frames)")
    pairs: int = Field(ge=0, description="consecutive frame pairs whose motion was estimated (frames - 1)")
    estimators: list[str] = Field(description="estimators run, e.g. ['learned', 'classical']")
    primary_estimator: str = Field(description="the estimator whose trajectory is trajectory.kitti.txt / .tum")
    path_length_m: float = Field(ge=0, description="path length of the primary estimate, metres")
    path_lengths_m: dict[str, float] = Field(default_factory=dict, description="path length of every estimate, metres")
    gt_path_length_m: float | None = Field(None, description="ground-truth path length over the processed frames, metres")
    duration_s: float = Field(ge=0, description="time spanned by the processed frames (last - first stamp), seconds")
    processing_s: float = Field(ge=0, description="wall-clock time of the whole job, seconds")
    evaluation: dict[str, EvaluationReport] | None = Field(
        None, description="per estimator, the evaluation against ground truth; null when the input has none")
    disagreement: DisagreementSummary | None = Field(None, description="estimator='both' only")
    finetune: FinetuneSummary | None = Field(None, description="when the job fine-tuned the learned model")
    artifacts: list[str] = Field(default_factory=list, description="file names written into the job's output folder")
    warnings: list[str] = Field(default_factory=list, description="things the user should know (nothing fatal)")


class EstimatorRun(BaseModel):
    """What one estimator reported: its facts (checkpoint, device, timings) and per-frame diagnostics."""

    info: dict[str, Any] = Field(default_factory=dict)
    frames: list[dict[str, Any]] = Field(default_factory=list, description="one diagnostics dict per trajectory entry")


class SequenceReport(BaseModel):
    """The input as the job saw it."""

    name: str = ""
    frames: int = Field(ge=0, description="stereo frames processed")
    first_index: int | None = Field(None, description="source index of the first processed frame")
    last_index: int | None = Field(None, description="source index of the last processed frame")
    calibration: dict[str, Any] = Field(default_factory=dict, description="fx, fy, cx, cy (px), baseline_m, width, height")
    has_ground_truth: bool = False
    info: dict[str, Any] = Field(default_factory=dict, description="reader facts: topics chosen, dropped frames, ...")


class JobReport(BaseModel):
    """Everything ``report.json`` holds: the summary plus the detail behind it."""

    format_version: int = 1
    summary: JobSummary
    params: JobParams
    sequence: SequenceReport
    estimators: dict[str, EstimatorRun] = Field(default_factory=dict)
    disagreement_frames: list[dict[str, Any]] | None = Field(
        None, description="per pair: index, previous_index, translation_m, rotation_deg, flagged")
    finetune: dict[str, Any] | None = Field(None, description="what fine-tuning did, when enabled")


# ----------------------------------------------------------------------------------------------- the job
# What ``GET /v1/jobs/{id}`` returns. The service keeps one durable record per job; this is its public view.

JobStatus = Literal["queued", "running", "succeeded", "failed", "cancelled"]
TERMINAL_STATUSES: tuple[str, ...] = ("succeeded", "failed", "cancelled")
JOB_STATUSES: tuple[str, ...] = ("queued", "running", "succeeded", "failed", "cancelled")


class JobProgress(BaseModel):
    """Where a job is: the pipeline stage and how far into it (frames, or steps when fine-tuning)."""

    stage: str = Field("queued", description="queued, opening, finetuning, classical, learned, evaluating, "
                                             "writing, done")
    done: int = Field(0, ge=0, description="units of work finished in this stage")
    total: int | None = Field(None, ge=0, description="units of work in this stage, when known")


class ErrorInfo(BaseModel):
    """Why something failed, in words the user can act on."""

    code: str = Field(description="short machine-readable reason, e.g. 'archive_unsafe_entry', 'internal_error'")
    message: str = Field(description="what went wrong and where (file, entry, parameter)")


class ErrorResponse(BaseModel):
    """The body of every 4xx/5xx answer of the API."""

    error: ErrorInfo


class Artifact(BaseModel):
    """One output file of a finished job."""

    name: str = Field(description="file name, e.g. 'trajectory.kitti.txt'")
    size: int = Field(ge=0, description="bytes")
    media_type: str = Field(description="MIME type")
    url: str = Field(description="where to download it (relative to the API root)")


class JobInput(BaseModel):
    """What the job reads: an uploaded file or a path on shared storage."""

    kind: Literal["upload", "uri"]
    name: str = Field(description="the uploaded file's name, or the input URI as given")
    size: int | None = Field(None, ge=0, description="bytes of the uploaded file")
    sha256: str | None = Field(None, description="hex SHA-256 of the uploaded file")


class Job(BaseModel):
    """A tgvo job as the API shows it. Times are UTC."""

    id: str
    status: JobStatus
    progress: JobProgress = Field(default_factory=JobProgress)
    created_at: datetime
    started_at: datetime | None = Field(None, description="when the latest attempt started running")
    finished_at: datetime | None = None
    params: JobParams
    input: JobInput
    error: ErrorInfo | None = Field(None, description="set when status is 'failed'")
    artifacts: list[Artifact] = Field(default_factory=list, description="set when status is 'succeeded'")
    summary: JobSummary | None = Field(None, description="the headline numbers, once succeeded")
    batch_id: str | None = None
    tenant: str
    attempts: int = Field(0, ge=0, description="how many times a worker started this job (redeliveries count)")
    cancel_requested: bool = False


class JobList(BaseModel):
    """One page of jobs, newest first."""

    items: list[Job]
    total: int = Field(ge=0, description="jobs matching the filter")
    next_cursor: str | None = Field(None, description="pass as ?cursor= for the next page; null on the last")


class JobFromUri(BaseModel):
    """``POST /v1/jobs`` with a JSON body: run on data already on shared storage (under an allowed root)."""

    model_config = ConfigDict(extra="forbid")

    input_uri: str = Field(min_length=1, max_length=4096,
                           description="file:///shared/logs/run1.mcap or an absolute path on the workers' storage")
    params: JobParams = Field(default_factory=JobParams)
