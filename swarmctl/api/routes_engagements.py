"""Start and stop engagements (mutating: bearer token)."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Depends, Request, status

from swarmctl.api.auth import require_token
from swarmctl.api.models import EngagementInfo, ErrorBody, StartEngagement

router = APIRouter(prefix="/engagements", tags=["engagements"])

_ERRORS: dict[int | str, dict[str, Any]] = {
    400: {"model": ErrorBody, "description": "unknown or invalid scenario"},
    401: {"model": ErrorBody, "description": "missing bearer token"},
    403: {"model": ErrorBody, "description": "wrong token"},
    409: {"model": ErrorBody, "description": "already flying, or cannot start here"},
}


@router.post(
    "",
    response_model=EngagementInfo,
    status_code=status.HTTP_202_ACCEPTED,
    dependencies=[Depends(require_token)],
    responses=_ERRORS,
    summary="Start an engagement of a scenario",
)
async def start(request: Request, body: StartEngagement | None = None) -> EngagementInfo:
    plane = request.app.state.plane
    return await plane.host.start(body or StartEngagement(), plane.policies)


@router.post(
    "/current/stop",
    response_model=EngagementInfo,
    dependencies=[Depends(require_token)],
    responses={k: v for k, v in _ERRORS.items() if k != 400},
    summary="Stop the engagement: every pursuer is put on hold before this returns",
)
async def stop(request: Request) -> EngagementInfo:
    return await request.app.state.plane.host.stop()
