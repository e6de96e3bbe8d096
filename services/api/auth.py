"""Bearer-token authentication: every request acts for one tenant.

``Authorization: Bearer <token>``; tokens are created with ``tgvo token create --tenant NAME`` and stored
hashed (services/tokens.py). With auth disabled (``TGVO_AUTH_ENABLED=false``, ``tgvo serve --no-auth``)
every request belongs to ``settings.public_tenant``.
"""

from __future__ import annotations

from fastapi import Depends, Request
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from services.api.errors import ApiError
from services.api.state import ApiState, get_state

bearer_scheme = HTTPBearer(auto_error=False, description="a token from `tgvo token create --tenant NAME`")

_CHALLENGE = {"WWW-Authenticate": "Bearer"}


def current_tenant(request: Request, credentials: HTTPAuthorizationCredentials | None = Depends(bearer_scheme),
                   state: ApiState = Depends(get_state)) -> str:
    """The tenant of this request; 401 when the token is missing or unknown."""
    if not state.settings.auth_enabled:
        return state.settings.public_tenant
    if request.headers.get("authorization") is None:
        raise ApiError(401, "unauthorized", "missing Authorization: Bearer <token> header", _CHALLENGE)
    if credentials is None or credentials.scheme.lower() != "bearer" or not credentials.credentials.strip():
        raise ApiError(401, "unauthorized", "the Authorization header must be 'Bearer <token>'", _CHALLENGE)
    tenant = state.tokens.tenant_for(credentials.credentials.strip())
    if tenant is None:
        raise ApiError(401, "unauthorized", "invalid or revoked token", _CHALLENGE)
    return tenant
