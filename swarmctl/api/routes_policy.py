"""The active policy: show it, hot-swap it with an uploaded checkpoint, roll it back."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Depends, HTTPException, Request

from swarmctl.api.auth import require_token
from swarmctl.api.models import ErrorBody, PolicyInfo, SwapInfo
from swarmctl.hotswap import PolicyManager, UploadTooLarge

router = APIRouter(prefix="/policy", tags=["policy"])

_AUTH: dict[int | str, dict[str, Any]] = {
    401: {"model": ErrorBody, "description": "missing bearer token"},
    403: {"model": ErrorBody, "description": "wrong token"},
}


def _info(pm: PolicyManager) -> PolicyInfo:
    cur = pm.current.public()
    return PolicyInfo(
        **cur,
        previous_id=pm.previous.id if pm.previous is not None else None,
        history=[SwapInfo(**e.as_dict()) for e in pm.history],
    )


@router.get("", response_model=PolicyInfo, summary="The active policy and the swap history")
async def show(request: Request) -> PolicyInfo:
    return _info(request.app.state.plane.policies)


async def _read_limited(request: Request, max_bytes: int) -> bytes:
    """The body, refusing (413) as soon as it passes ``max_bytes``: never buffer more."""
    declared = request.headers.get("content-length")
    if declared is not None and declared.isdigit() and int(declared) > max_bytes:
        raise UploadTooLarge(int(declared), max_bytes)
    chunks: list[bytes] = []
    size = 0
    async for chunk in request.stream():
        size += len(chunk)
        if size > max_bytes:
            raise UploadTooLarge(size, max_bytes)
        chunks.append(chunk)
    return b"".join(chunks)


@router.put(
    "",
    response_model=PolicyInfo,
    dependencies=[Depends(require_token)],
    openapi_extra={
        "requestBody": {
            "required": True,
            "description": "the checkpoint file (safetensors + swarmctl metadata)",
            "content": {
                "application/octet-stream": {"schema": {"type": "string", "format": "binary"}}
            },
        }
    },
    responses={
        400: {"model": ErrorBody, "description": "not a safetensors file"},
        409: {"model": ErrorBody, "description": "cannot fly the running scenario"},
        413: {"model": ErrorBody, "description": "above the size limit"},
        415: {"model": ErrorBody, "description": "not application/octet-stream"},
        422: {"model": ErrorBody, "description": "bad metadata, architecture, weights or actions"},
        **_AUTH,
    },
    summary="Hot-swap: validate the uploaded checkpoint, fly it from the next tick",
)
async def upload(request: Request) -> PolicyInfo:
    ctype = request.headers.get("content-type", "").split(";")[0].strip().lower()
    if ctype != "application/octet-stream":
        raise HTTPException(
            415,
            detail={
                "error": "unsupported_media_type",
                "reason": "send the checkpoint as application/octet-stream, "
                f"not {ctype or 'no content type'}",
            },
        )
    pm: PolicyManager = request.app.state.plane.policies
    data = await _read_limited(request, pm.max_bytes)
    await pm.upload(data)
    return _info(pm)


@router.post(
    "/rollback",
    response_model=PolicyInfo,
    dependencies=[Depends(require_token)],
    responses={409: {"model": ErrorBody, "description": "nothing to roll back to"}, **_AUTH},
    summary="Fly the previous policy again (from the next tick)",
)
async def rollback(request: Request) -> PolicyInfo:
    pm: PolicyManager = request.app.state.plane.policies
    await pm.rollback()
    return _info(pm)
