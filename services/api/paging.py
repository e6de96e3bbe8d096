"""Offset cursors for the listings (``GET /v1/jobs``, ``GET /v1/batches``): ``?cursor=`` is a decimal offset."""

from __future__ import annotations

import re

from services.api.errors import ApiError

CURSOR = re.compile(r"^[0-9]{1,12}$")


def cursor_offset(cursor: str | None) -> int:
    """The offset a ``next_cursor`` stands for (0 without one); 422 for anything else, such as ``"¹"``,
    which ``str.isdigit`` would let through."""
    if cursor is None:
        return 0
    if not CURSOR.match(cursor):
        raise ApiError(422, "invalid_request", "cursor must be a value returned as next_cursor")
    return int(cursor)


def next_cursor(offset: int, limit: int, total: int) -> str | None:
    """The cursor of the page after ``[offset, offset + limit)``, or None on the last page."""
    return str(offset + limit) if offset + limit < total else None
