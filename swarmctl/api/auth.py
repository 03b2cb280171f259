"""Bearer-token guard for every mutating endpoint.

No token configured is only allowed on a loopback bind (checked before the server
starts, :func:`check_bind`): then mutating calls are open to local processes, as any
local process could also reach the vehicles' MAVLink ports. With a token, a request
without ``Authorization: Bearer ...`` gets 401 and a wrong token 403; tokens are
compared in constant time.
"""

from __future__ import annotations

import hmac

from fastapi import HTTPException, Request, status
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from swarmctl.api.bind import BindRefused, check_bind, is_loopback, parse_api_address

__all__ = ["BindRefused", "check_bind", "is_loopback", "parse_api_address", "require_token"]

_bearer = HTTPBearer(auto_error=False, description="the service's token (--token, SWARMCTL_TOKEN)")


async def require_token(request: Request) -> None:
    """FastAPI dependency: the configured token, or 401/403."""
    token: str | None = request.app.state.plane.token
    if not token:
        return
    creds: HTTPAuthorizationCredentials | None = await _bearer(request)
    if creds is None:
        raise HTTPException(
            status.HTTP_401_UNAUTHORIZED,
            detail={"error": "unauthorized", "reason": "missing bearer token"},
            headers={"WWW-Authenticate": "Bearer"},
        )
    if not hmac.compare_digest(creds.credentials.encode(), token.encode()):
        raise HTTPException(
            status.HTTP_403_FORBIDDEN, detail={"error": "forbidden", "reason": "wrong token"}
        )
