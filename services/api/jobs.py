"""``/v1/jobs``: submit, look up, list, cancel, download artifacts, and delete.

A tenant sees only its own jobs: someone else's job id answers 404, exactly like an unknown one.
"""

from __future__ import annotations

from typing import Literal

from fastapi import APIRouter, Depends, Query, Request
from fastapi.responses import FileResponse, JSONResponse, Response
from starlette.concurrency import run_in_threadpool

from api_schemas.jobs import Artifact, ErrorResponse, Job, JobList
from services.api.auth import current_tenant
from services.api import cancellation
from services.api.errors import ApiError, deletion_response
from services.api.paging import cursor_offset, next_cursor
from services.api.state import ApiState, get_state
from services.api.submission import Submission, create_job, submit_idempotently
from services.store import JobRecord

router = APIRouter(prefix="/v1/jobs", tags=["jobs"])

ERRORS = {code: {"model": ErrorResponse} for code in (401, 404)}

SUBMIT_BODY = {
    "required": True,
    "content": {
        "multipart/form-data": {
            "schema": {
                "type": "object",
                "required": ["file"],
                "properties": {
                    "file": {"type": "string", "format": "binary",
                             "description": "the input: .mcap, .zip, .tar, .tar.gz or .tgz"},
                    "params": {"type": "string", "description": "JobParams as JSON (default {})"},
                },
            }
        },
        "application/json": {"schema": {"$ref": "#/components/schemas/JobFromUri"}},
    },
}


def _job_or_404(state: ApiState, job_id: str, tenant: str) -> JobRecord:
    record = state.store.get_for_tenant(job_id, tenant)
    if record is None:
        raise ApiError(404, "not_found", f"no job {job_id!r}")
    return record


def _created(job: Job, replayed: bool) -> JSONResponse:
    headers = {"Location": f"/v1/jobs/{job.id}"}
    if replayed:
        headers["Idempotent-Replayed"] = "true"
    return JSONResponse(job.model_dump(mode="json"), status_code=202, headers=headers)


@router.post("", status_code=202, response_model=Job, openapi_extra={"requestBody": SUBMIT_BODY},
             responses={**ERRORS, **{c: {"model": ErrorResponse} for c in (400, 403, 409, 413, 415, 422, 503)}},
             summary="Submit a job: upload a log/archive, or name an input on shared storage")
async def submit_job(request: Request, tenant: str = Depends(current_tenant),
                     state: ApiState = Depends(get_state)) -> JSONResponse:
    """``multipart/form-data`` (``file`` + ``params``) or JSON ``{input_uri, params}``; 202 + Location.

    An ``Idempotency-Key`` header makes retries safe: the same request returns the same job.
    """

    def create(sub: Submission, key_hash: str | None) -> Job:
        return create_job(state, tenant, sub.inputs[0], sub.params, key_hash=key_hash, fp=sub.fingerprint).public()

    def load(job_id: str) -> Job | None:
        record = state.store.get_for_tenant(job_id, tenant)
        return record.public() if record is not None else None

    job, replayed = await submit_idempotently(request, state, tenant, kind="job", many=False, create=create,
                                              load=load)
    return _created(job, replayed)


@router.get("", response_model=JobList, responses=ERRORS, summary="List this tenant's jobs, newest first")
def list_jobs(status: Literal["queued", "running", "succeeded", "failed", "cancelled"] | None = None,
              batch_id: str | None = Query(None, max_length=64),
              limit: int = Query(50, ge=1, le=500), cursor: str | None = Query(None, max_length=20),
              tenant: str = Depends(current_tenant), state: ApiState = Depends(get_state)) -> JobList:
    """Filter by ``status`` and ``batch_id``; page with ``limit`` and the returned ``next_cursor``."""
    offset = cursor_offset(cursor)
    records, total = state.store.list(tenant=tenant, status=status, batch_id=batch_id, offset=offset, limit=limit)
    return JobList(items=[r.public() for r in records], total=total, next_cursor=next_cursor(offset, limit, total))


@router.get("/{job_id}", response_model=Job, responses=ERRORS, summary="One job: status, progress, results")
def get_job(job_id: str, tenant: str = Depends(current_tenant), state: ApiState = Depends(get_state)) -> Job:
    return _job_or_404(state, job_id, tenant).public()


@router.post("/{job_id}/cancel", status_code=202, response_model=Job,
             responses={**ERRORS, 409: {"model": ErrorResponse}}, summary="Cancel a queued or running job")
def cancel_job(job_id: str, tenant: str = Depends(current_tenant), state: ApiState = Depends(get_state)) -> Job:
    """A queued job is cancelled at once; a running one stops at its next check (a few frames). 409 if finished."""
    _job_or_404(state, job_id, tenant)
    try:
        return cancellation.cancel(state, job_id).public()
    except cancellation.JobFinished as exc:
        raise ApiError(409, "job_finished", f"job {job_id} already {exc.status}; nothing to cancel") from None
    except KeyError:  # deleted since the lookup
        raise ApiError(404, "not_found", f"no job {job_id!r}") from None


@router.delete("/{job_id}", status_code=204, response_class=Response,
               responses={**ERRORS, 409: {"model": ErrorResponse}},
               summary="Delete a finished job: its record, its uploaded input and its artifacts")
def delete_job(job_id: str, tenant: str = Depends(current_tenant), state: ApiState = Depends(get_state)) -> Response:
    """204 once deleted; 409 while the job is queued or running (cancel it first). An input named by
    ``input_uri`` stays where it is, and a checkpoint the job registered (``finetune.save_as``) stays too."""
    _job_or_404(state, job_id, tenant)
    return deletion_response(lambda: state.store.delete(job_id), not_found=f"no job {job_id!r}",
                             when_active=lambda exc: f"job {job_id} is {exc.status}; cancel it first "
                             f"(POST /v1/jobs/{job_id}/cancel) and delete it once it is cancelled")


@router.get("/{job_id}/artifacts", response_model=list[Artifact], responses=ERRORS,
            summary="The files a finished job wrote")
def list_artifacts(job_id: str, tenant: str = Depends(current_tenant),
                   state: ApiState = Depends(get_state)) -> list[Artifact]:
    return _job_or_404(state, job_id, tenant).artifacts


@router.get("/{job_id}/artifacts/{name}", responses={**ERRORS, 206: {"description": "a byte range"},
                                                     416: {"model": ErrorResponse}},
            response_class=FileResponse, summary="Download one artifact (Range requests answer 206)")
async def get_artifact(job_id: str, name: str, tenant: str = Depends(current_tenant),
                       state: ApiState = Depends(get_state)) -> FileResponse:
    record = await run_in_threadpool(_job_or_404, state, job_id, tenant)
    artifact = next((a for a in record.artifacts if a.name == name), None)
    if artifact is None:
        raise ApiError(404, "not_found", f"job {job_id} has no artifact {name!r}")
    path = state.store.artifacts_dir(job_id) / artifact.name
    if not path.is_file():
        raise ApiError(404, "not_found", f"artifact {name!r} of job {job_id} is no longer stored")
    return FileResponse(path, media_type=artifact.media_type)
