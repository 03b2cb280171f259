"""Read-only endpoints: health, status (engagement + tick statistics), vehicles, metrics."""

from __future__ import annotations

import time

from fastapi import APIRouter, Request, Response
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest

from swarmctl.api.models import Health, StatusInfo, VehicleInfo

router = APIRouter(tags=["status"])


@router.get("/health", response_model=Health, summary="Liveness")
async def health() -> Health:
    from swarmctl.api.models import service_version

    __version__ = service_version()

    return Health(version=__version__)


@router.get("/status", response_model=StatusInfo, summary="Engagement state and tick statistics")
async def status(request: Request) -> StatusInfo:
    plane = request.app.state.plane
    host = plane.host
    ctl = host.last_controller
    pm = plane.policies
    flying_ctl = host.controller()
    applied = flying_ctl is None or flying_ctl.policy is pm.current.policy
    pub = plane.publisher
    mqtt = None
    if pub is not None:
        st = pub.stats
        mqtt = {
            "connected": st.connected,
            "connects": st.connects,
            "sent": dict(st.sent),
            "dropped": dict(st.dropped),
            "queued": pub.queued,
        }
    return StatusInfo(
        engagement=host.info(),
        loop=ctl.stats.summary() if ctl is not None else None,
        policy_id=pm.current.id,
        policy_applied=applied,
        swaps=len(pm.history),
        mqtt=mqtt,
        uptime_s=round(time.time() - plane.started_unix_s, 3),
    )


@router.get("/vehicles", response_model=list[VehicleInfo], summary="Vehicles of the engagement")
async def vehicles(request: Request) -> list[VehicleInfo]:
    return request.app.state.plane.host.vehicles()


@router.get(
    "/metrics",
    summary="Prometheus metrics",
    response_class=Response,
    responses={200: {"content": {CONTENT_TYPE_LATEST: {}}}},
)
async def metrics(request: Request) -> Response:
    return Response(generate_latest(request.app.state.metrics), media_type=CONTENT_TYPE_LATEST)
