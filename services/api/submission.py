"""Turning a POST (upload or input URIs + params) into queued jobs, with Idempotency-Key handling.

Shared by ``POST /v1/jobs`` (one input) and ``POST /v1/batches`` (many inputs, one params). The body is
either ``multipart/form-data`` (file parts named ``file`` + a ``params`` JSON field), streamed to the data
volume, or JSON naming inputs already on shared storage.

Idempotency (NOTES.md): the key is claimed with ``SET NX`` before the body is read. A request under a key
that is still in flight gets 409; under a finished key the body is read and fingerprinted: the same
content returns the original job or batch, different content is 422.
"""

from __future__ import annotations

import os
import secrets
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Literal, TypeVar

from pydantic import BaseModel, ValidationError
from starlette.concurrency import run_in_threadpool
from starlette.requests import Request

from api_schemas.batches import BatchFromUris
from api_schemas.jobs import ErrorInfo, JobFromUri, JobInput, JobParams
from services.api.errors import ApiError, describe_validation_errors
from services.api.inputs import check_kind, check_magic, resolve_input_uri
from services.api.state import ApiState
from services.api.uploads import check_content_length, fsync_file, receive_multipart
from services.store import JobRecord, fingerprint, hash_idempotency_key, new_id, remove_tree, utc_now
from services.worker.celery_app import TASK_NAME

MAX_KEY_LENGTH = 255
T = TypeVar("T")


@dataclass
class PreparedInput:
    """One input of a submission, checked: an upload on disk or a resolved path on shared storage."""

    kind: Literal["upload", "uri"]
    name: str
    path: Path
    size: int | None = None
    sha256: str | None = None


@dataclass
class Submission:
    """A parsed, validated POST body."""

    inputs: list[PreparedInput]
    params: JobParams
    upload_dir: Path | None = None
    fingerprint: str = ""

    def discard(self) -> None:
        """Delete whatever of the upload was not moved into a job."""
        if self.upload_dir is not None:
            remove_tree(self.upload_dir)


def _parse_params(text: str | None) -> JobParams:
    if text is None or not text.strip():
        return JobParams()
    try:
        return JobParams.model_validate_json(text)
    except ValidationError as exc:
        errors = exc.errors()
        if errors and errors[0].get("type") == "json_invalid":
            raise ApiError(422, "invalid_params", f"params is not valid JSON: {errors[0].get('msg')}") from None
        raise ApiError(422, "invalid_params", describe_validation_errors(errors, prefix="params.")) from None


async def _read_json(request: Request, limit: int, model: type[BaseModel]) -> BaseModel:
    check_content_length(request, limit)
    body = bytearray()
    async for chunk in request.stream():
        body += chunk
        if len(body) > limit:
            raise ApiError(413, "payload_too_large", f"JSON bodies are limited to {limit} bytes")
    try:
        return model.model_validate_json(bytes(body))
    except ValidationError as exc:
        errors = exc.errors()
        if errors and errors[0].get("type") == "json_invalid":
            raise ApiError(422, "invalid_request", f"the body is not valid JSON: {errors[0].get('msg')}") from None
        raise ApiError(422, "invalid_request", describe_validation_errors(errors)) from None


async def read_submission(request: Request, state: ApiState, *, many: bool) -> Submission:
    """Parse and check a POST body (one input, or ``many``); uploads land in a private folder."""
    settings = state.settings
    content_type = request.headers.get("content-type", "").split(";", 1)[0].strip().lower()
    if content_type == "application/json":
        model = BatchFromUris if many else JobFromUri
        body = await _read_json(request, settings.max_params_bytes + 4200 * (settings.max_batch_jobs if many else 1),
                                model)  # params plus up to 4 KiB per input URI
        uris = body.input_uris if many else [body.input_uri]
        if len(uris) > settings.max_batch_jobs:
            raise ApiError(422, "too_many_inputs", f"a batch may hold at most {settings.max_batch_jobs} inputs")
        inputs = []
        for uri in uris:
            path = await run_in_threadpool(resolve_input_uri, uri, settings.input_roots)
            inputs.append(PreparedInput(kind="uri", name=uri, path=path))
        sub = Submission(inputs=inputs, params=body.params)
        sub.fingerprint = fingerprint("uri", sub.params.model_dump(mode="json"), [str(i.path) for i in inputs])
        return sub
    if content_type == "multipart/form-data":
        upload_dir = state.store.uploads_dir() / secrets.token_hex(12)
        sub = Submission(inputs=[], params=JobParams(), upload_dir=upload_dir)
        try:
            form = await receive_multipart(
                request, upload_dir, file_fields={"file"}, max_file_bytes=settings.max_upload_bytes,
                max_field_bytes=settings.max_params_bytes, max_files=settings.max_batch_jobs if many else 1)
            unknown = sorted(set(form.fields) - {"params"})
            if unknown:
                raise ApiError(422, "invalid_request", f"unknown form field(s): {', '.join(unknown)}")
            if not form.files:
                raise ApiError(422, "missing_file", "the form has no 'file' part with a file name")
            sub.params = _parse_params(form.fields.get("params"))
            for received in form.files:
                kind = check_kind(received.filename)
                check_magic(received.filename, kind, received.head)
                sub.inputs.append(PreparedInput(kind="upload", name=received.filename, path=received.path,
                                                size=received.size, sha256=received.sha256))
        except BaseException:
            sub.discard()
            raise
        sub.fingerprint = fingerprint("upload", sub.params.model_dump(mode="json"),
                                      [(i.name, i.sha256) for i in sub.inputs])
        return sub
    raise ApiError(415, "unsupported_media_type",
                   "send multipart/form-data (file + params) or application/json (input_uri + params)")


def idempotency_key_hash(request: Request) -> str | None:
    """The hashed Idempotency-Key of the request, or None; 422 when the key is unusable."""
    key = request.headers.get("idempotency-key")
    if key is None:
        return None
    if not key.strip() or len(key) > MAX_KEY_LENGTH:
        raise ApiError(422, "invalid_idempotency_key", f"Idempotency-Key must be 1-{MAX_KEY_LENGTH} characters")
    return hash_idempotency_key(key)


def create_job(state: ApiState, tenant: str, item: PreparedInput, params: JobParams, *,
               batch_id: str | None = None, key_hash: str | None = None, fp: str | None = None) -> JobRecord:
    """Record a queued job for one input (moving its upload into the job folder) and send its task."""
    store = state.store
    job_id = new_id()
    input_path = item.path
    if item.kind == "upload":
        target = store.job_dir(job_id) / "input" / item.name
        target.parent.mkdir(parents=True, exist_ok=True)
        fsync_file(item.path)
        os.replace(item.path, target)
        input_path = target
    record = JobRecord(
        id=job_id, status="queued", created_at=utc_now(), params=params,
        input=JobInput(kind=item.kind, name=item.name, size=item.size, sha256=item.sha256),
        tenant=tenant, batch_id=batch_id, input_path=str(input_path), idempotency_key=key_hash, fingerprint=fp)
    store.create(record)
    try:
        state.celery.send_task(TASK_NAME, args=[job_id], task_id=job_id, queue=state.settings.queue)
    except Exception as exc:
        def fail(r: JobRecord) -> None:
            r.status = "failed"
            r.finished_at = utc_now()
            r.error = ErrorInfo(code="queue_unavailable", message="the job could not be queued; submit it again")

        store.update(job_id, fail)
        raise ApiError(503, "queue_unavailable", f"the job queue is unreachable ({type(exc).__name__})",
                       {"Retry-After": "5"}) from None
    return record



async def submit_idempotently(request: Request, state: ApiState, tenant: str, *, kind: str, many: bool,
                              create: Callable[[Submission, str | None], T],
                              load: Callable[[str], T | None]) -> tuple[T, bool]:
    """Read the body and ``create`` the job(s), honouring Idempotency-Key; returns (object, replayed)."""
    store = state.store
    key_hash = idempotency_key_hash(request)
    replay = None
    if key_hash is not None:
        replay = await run_in_threadpool(store.claim_idempotency, tenant, key_hash)
        if replay is not None and replay.state != "done":
            raise ApiError(409, "idempotency_in_flight",
                           "a request with this Idempotency-Key is still being processed; retry later")
    claimed = key_hash is not None and replay is None
    try:
        submission = await read_submission(request, state, many=many)
    except BaseException:
        if claimed:
            await run_in_threadpool(store.release_idempotency, tenant, key_hash)
        raise
    try:
        if replay is not None:
            if replay.kind != kind or replay.fingerprint != submission.fingerprint:
                raise ApiError(422, "idempotency_key_reused",
                               "this Idempotency-Key was used for a different request")
            existing = await run_in_threadpool(load, replay.id)
            if existing is None:
                raise ApiError(422, "idempotency_key_reused", "this Idempotency-Key refers to a deleted request")
            return existing, True
        try:
            created = await run_in_threadpool(create, submission, key_hash)
        except BaseException:
            if claimed:
                await run_in_threadpool(store.release_idempotency, tenant, key_hash)
            raise
        if claimed:
            await run_in_threadpool(store.complete_idempotency, tenant, key_hash, kind,
                                    getattr(created, "id"), submission.fingerprint)
        return created, False
    finally:
        submission.discard()
