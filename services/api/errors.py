"""API errors: every 4xx/5xx answer is ``{"error": {"code", "message"}}`` (api_schemas.jobs.ErrorResponse).

Route code raises :class:`ApiError`; :func:`install_error_handlers` maps it, FastAPI's validation errors,
Starlette's HTTP errors, :class:`~model.errors.InputError` (422), an unreachable Redis or a busy record
(503) and anything unexpected (500, logged with its traceback) to that shape.
"""

from __future__ import annotations

import logging
from collections.abc import Callable

import redis
from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, Response
from starlette.exceptions import HTTPException as StarletteHTTPException

from model.errors import InputError
from services.store import JobActiveError, StoreBusyError

log = logging.getLogger(__name__)

STATUS_CODES = {400: "bad_request", 401: "unauthorized", 403: "forbidden", 404: "not_found",
                405: "method_not_allowed", 409: "conflict", 411: "length_required", 413: "payload_too_large",
                415: "unsupported_media_type", 416: "range_not_satisfiable", 422: "invalid_request",
                500: "internal_error", 503: "service_unavailable"}


class ApiError(Exception):
    """An answer other than success: HTTP status, a short code and a message for the user."""

    def __init__(self, status: int, code: str, message: str, headers: dict[str, str] | None = None) -> None:
        super().__init__(message)
        self.status = status
        self.code = code
        self.message = message
        self.headers = headers


def error_response(status: int, code: str, message: str, headers: dict[str, str] | None = None) -> JSONResponse:
    """The JSON error body with its status."""
    return JSONResponse({"error": {"code": code, "message": message}}, status_code=status, headers=headers)


def deletion_response(delete: Callable[[], object], *, not_found: str,
                      when_active: Callable[[JobActiveError], str]) -> Response:
    """Run a store deletion and answer 204: a KeyError (gone since the route's lookup) is a 404 with
    ``not_found``, a :class:`JobActiveError` a 409 with ``when_active(error)``."""
    try:
        delete()
    except KeyError:
        raise ApiError(404, "not_found", not_found) from None
    except JobActiveError as exc:
        raise ApiError(409, "job_active", when_active(exc)) from None
    return Response(status_code=204)


def describe_validation_errors(errors: list[dict], prefix: str = "") -> str:
    """Pydantic/FastAPI validation errors as one readable line: ``params.stride: must be >= 1; ...``."""
    parts = []
    for err in errors[:10]:
        loc = ".".join(str(p) for p in err.get("loc", ()) if p not in ("body",))
        parts.append(f"{prefix}{loc}: {err.get('msg', 'invalid')}" if loc or prefix else err.get("msg", "invalid"))
    more = f" (and {len(errors) - 10} more)" if len(errors) > 10 else ""
    return "; ".join(parts) + more


def install_error_handlers(app: FastAPI) -> None:
    """Register the handlers that give every error the same JSON shape."""

    @app.exception_handler(ApiError)
    async def _api_error(request: Request, exc: ApiError) -> JSONResponse:
        return error_response(exc.status, exc.code, exc.message, exc.headers)

    @app.exception_handler(RequestValidationError)
    async def _validation(request: Request, exc: RequestValidationError) -> JSONResponse:
        return error_response(422, "invalid_request", describe_validation_errors(list(exc.errors())))

    @app.exception_handler(StarletteHTTPException)
    async def _http(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        code = STATUS_CODES.get(exc.status_code, "error")
        return error_response(exc.status_code, code, str(exc.detail), getattr(exc, "headers", None))

    @app.exception_handler(InputError)
    async def _input(request: Request, exc: InputError) -> JSONResponse:
        return error_response(422, exc.code or "invalid_input", str(exc))

    @app.exception_handler(redis.exceptions.ConnectionError)
    async def _redis_down(request: Request, exc: Exception) -> JSONResponse:
        log.error("Redis unreachable: %s", exc)
        return error_response(503, "service_unavailable", "the job store is unreachable; retry shortly",
                              {"Retry-After": "5"})

    @app.exception_handler(StoreBusyError)
    async def _busy(request: Request, exc: Exception) -> JSONResponse:
        return error_response(503, "busy", str(exc), {"Retry-After": "1"})
