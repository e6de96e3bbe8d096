"""``/v1/batches``: many inputs with shared params, followed as one (counts and a metrics table), cancelled and
deleted as one."""

from __future__ import annotations

from fastapi import APIRouter, Depends, Query, Request
from fastapi.responses import JSONResponse, Response

from api_schemas.batches import Batch, BatchJobRow, BatchList, BatchSummary
from api_schemas.jobs import JOB_STATUSES, TERMINAL_STATUSES, ErrorInfo, ErrorResponse
from services.api import cancellation
from services.api.auth import current_tenant
from services.api.errors import ApiError, deletion_response
from services.api.paging import cursor_offset, next_cursor
from services.api.state import ApiState, get_state
from services.api.submission import Submission, create_job, submit_idempotently
from services.store import BatchRecord, JobRecord, new_id, utc_now

router = APIRouter(prefix="/v1/batches", tags=["batches"])

SUBMIT_BODY = {
    "required": True,
    "content": {
        "multipart/form-data": {
            "schema": {
                "type": "object",
                "required": ["file"],
                "properties": {
                    "file": {"type": "array", "items": {"type": "string", "format": "binary"},
                             "description": "one or more inputs (.mcap, .zip, .tar, .tar.gz, .tgz), one job each"},
                    "params": {"type": "string", "description": "JobParams as JSON, shared by every job"},
                },
            }
        },
        "application/json": {"schema": {"$ref": "#/components/schemas/BatchFromUris"}},
    },
}


def job_row(record: JobRecord | None, job_id: str) -> BatchJobRow:
    """A batch table row: the job's status and, once it succeeded, its headline metrics."""
    if record is None:  # a record deleted by hand, or a deletion a killed process left unfinished
        return BatchJobRow(job_id=job_id, input="?", status="failed",
                           error=ErrorInfo(code="record_missing", message=f"job {job_id} has no record"))
    row = BatchJobRow(job_id=record.id, input=record.input.name, status=record.status, error=record.error)
    summary = record.summary
    if summary is not None:
        row.frames = summary.frames
        row.path_length_m = summary.path_length_m
        row.gt_path_length_m = summary.gt_path_length_m
        row.processing_s = summary.processing_s
        report = (summary.evaluation or {}).get(summary.primary_estimator)
        if report is not None:
            row.t_err_pct = report.t_err_pct
            row.r_err_deg_per_100m = report.r_err_deg_per_100m
            row.ate_rmse_m = report.ate_rmse_m
    return row


def batch_view(state: ApiState, batch: BatchRecord) -> Batch:
    """The batch with its jobs' current counts and rows."""
    rows = [job_row(state.store.get(job_id), job_id) for job_id in batch.job_ids]
    counts = {status: 0 for status in JOB_STATUSES}
    for row in rows:
        counts[row.status] += 1
    return Batch(id=batch.id, tenant=batch.tenant, created_at=batch.created_at, params=batch.params,
                 job_ids=batch.job_ids, counts=counts,
                 finished=all(row.status in TERMINAL_STATUSES for row in rows), jobs=rows)


def batch_summary(state: ApiState, batch: BatchRecord) -> BatchSummary:
    """The batch's listing line: its jobs counted per status."""
    view = batch_view(state, batch)
    return BatchSummary(id=view.id, created_at=view.created_at, jobs=len(view.job_ids), counts=view.counts,
                        finished=view.finished)


@router.post("", status_code=202, response_model=Batch, openapi_extra={"requestBody": SUBMIT_BODY},
             responses={c: {"model": ErrorResponse} for c in (400, 401, 403, 409, 413, 415, 422, 503)},
             summary="Submit a batch: several uploads or input URIs sharing one params")
async def submit_batch(request: Request, tenant: str = Depends(current_tenant),
                       state: ApiState = Depends(get_state)) -> JSONResponse:
    """One job per input, all with the batch's id; 202 + Location. Honours ``Idempotency-Key``."""

    def create(sub: Submission, key_hash: str | None) -> Batch:
        batch = BatchRecord(id=new_id(), tenant=tenant, created_at=utc_now(), params=sub.params, job_ids=[],
                            idempotency_key=key_hash, fingerprint=sub.fingerprint)
        jobs = [create_job(state, tenant, item, sub.params, batch_id=batch.id) for item in sub.inputs]
        batch.job_ids = [job.id for job in jobs]
        state.store.create_batch(batch)
        return batch_view(state, batch)

    def load(batch_id: str) -> Batch | None:
        batch = state.store.get_batch(batch_id, tenant)
        return batch_view(state, batch) if batch is not None else None

    view, replayed = await submit_idempotently(request, state, tenant, kind="batch", many=True, create=create,
                                               load=load)
    headers = {"Location": f"/v1/batches/{view.id}"}
    if replayed:
        headers["Idempotent-Replayed"] = "true"
    return JSONResponse(view.model_dump(mode="json"), status_code=202, headers=headers)


@router.get("", response_model=BatchList, responses={401: {"model": ErrorResponse}},
            summary="List this tenant's batches, newest first, with their jobs counted per status")
def list_batches(limit: int = Query(20, ge=1, le=200), cursor: str | None = Query(None, max_length=20),
                 tenant: str = Depends(current_tenant), state: ApiState = Depends(get_state)) -> BatchList:
    """Page with ``limit`` and the returned ``next_cursor``; ``GET /v1/batches/{id}`` has a batch's table."""
    offset = cursor_offset(cursor)
    batches, total = state.store.list_batches(tenant, offset=offset, limit=limit)
    return BatchList(items=[batch_summary(state, b) for b in batches], total=total,
                     next_cursor=next_cursor(offset, limit, total))


@router.get("/{batch_id}", response_model=Batch, responses={c: {"model": ErrorResponse} for c in (401, 404)},
            summary="A batch: jobs per status and every job's metrics")
def get_batch(batch_id: str, tenant: str = Depends(current_tenant), state: ApiState = Depends(get_state)) -> Batch:
    batch = state.store.get_batch(batch_id, tenant)
    if batch is None:
        raise ApiError(404, "not_found", f"no batch {batch_id!r}")
    return batch_view(state, batch)


@router.post("/{batch_id}/cancel", status_code=202, response_model=Batch,
             responses={c: {"model": ErrorResponse} for c in (401, 404, 409)},
             summary="Cancel every queued or running job of a batch")
def cancel_batch(batch_id: str, tenant: str = Depends(current_tenant), state: ApiState = Depends(get_state)) -> Batch:
    """Queued jobs are cancelled at once, running ones stop within a few frames, finished ones keep their
    results; returns the batch as the cancellation left it. 409 when none of its jobs was queued or running."""
    batch = state.store.get_batch(batch_id, tenant)
    if batch is None:
        raise ApiError(404, "not_found", f"no batch {batch_id!r}")
    cancelled = 0
    for job_id in batch.job_ids:
        try:
            cancellation.cancel(state, job_id)
            cancelled += 1
        except (cancellation.JobFinished, KeyError):  # finished, or deleted since the batch was read
            continue
    if cancelled == 0:
        raise ApiError(409, "batch_finished", f"every job of batch {batch_id} has already finished; "
                       "nothing to cancel")
    return batch_view(state, batch)


@router.delete("/{batch_id}", status_code=204, response_class=Response,
               responses={c: {"model": ErrorResponse} for c in (401, 404, 409)},
               summary="Delete a finished batch with all its jobs' records, uploads and artifacts")
def delete_batch(batch_id: str, tenant: str = Depends(current_tenant),
                 state: ApiState = Depends(get_state)) -> Response:
    """204 once deleted; 409, with nothing deleted, while any of its jobs is queued or running."""
    if state.store.get_batch(batch_id, tenant) is None:
        raise ApiError(404, "not_found", f"no batch {batch_id!r}")
    return deletion_response(lambda: state.store.delete_batch(batch_id), not_found=f"no batch {batch_id!r}",
                             when_active=lambda exc: f"job {exc.job_id} of batch {batch_id} is {exc.status}; "
                             "nothing was deleted: cancel its unfinished jobs (POST "
                             f"/v1/batches/{batch_id}/cancel) or wait for them, then delete the batch")
