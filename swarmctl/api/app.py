"""The FastAPI app of the control plane.

``create_app(plane)`` builds the app; its lifespan puts the plane on ``app.state`` (no
module globals), so one process can serve several apps and tests build their own.
Every error the routes raise on purpose answers ``{"error": code, "reason": ...}``.
"""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from typing import TYPE_CHECKING

from fastapi import FastAPI, Request
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException

from swarmctl.api import routes_engagements, routes_policy, routes_status, web
from swarmctl.api.host import HostError
from swarmctl.hotswap import HotSwapError

if TYPE_CHECKING:
    from swarmctl.api.host import PlaneState

__all__ = ["create_app"]


def create_app(plane: PlaneState, *, web_rate_hz: float = web.DEFAULT_RATE_HZ) -> FastAPI:
    """``web_rate_hz``: frames per second of the live web view's stream."""
    from swarmctl.api.models import service_version

    __version__ = service_version()
    from swarmctl.metrics import make_registry

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        app.state.plane = plane
        app.state.metrics = make_registry(plane)
        feed = web.WebFeed(plane.host, plane.policies, rate_hz=web_rate_hz)
        app.state.web = feed
        feed.attach()
        task = asyncio.create_task(feed.run(), name="web-view-feed")
        try:
            yield
        finally:
            feed.detach()
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await task
            del app.state.plane

    app = FastAPI(
        title="swarmctl control plane",
        version=__version__,
        description="Status, engagements and policy hot-swap of a swarmctl ground station. "
        "Mutating calls need `Authorization: Bearer <token>` when a token is configured.",
        lifespan=lifespan,
    )

    @app.exception_handler(HotSwapError)
    async def _hotswap(_req: Request, exc: HotSwapError) -> JSONResponse:
        return JSONResponse({"error": exc.code, "reason": exc.reason}, status_code=exc.status_code)

    @app.exception_handler(HostError)
    async def _host(_req: Request, exc: HostError) -> JSONResponse:
        return JSONResponse({"error": exc.code, "reason": exc.reason}, status_code=exc.status_code)

    @app.exception_handler(HTTPException)
    async def _http(_req: Request, exc: HTTPException) -> JSONResponse:
        body = exc.detail if isinstance(exc.detail, dict) else {
            "error": f"http_{exc.status_code}", "reason": str(exc.detail)
        }
        return JSONResponse(body, status_code=exc.status_code, headers=exc.headers)

    app.include_router(routes_status.router)
    app.include_router(routes_engagements.router)
    app.include_router(routes_policy.router)
    app.include_router(web.router)
    web.mount_static(app)
    return app
