"""The REST API on a real uvicorn (free loopback port) with an httpx client: health,
OpenAPI, tokens, good uploads, every kind of bad upload (specific 4xx, policy unchanged),
rollback, metrics."""

from __future__ import annotations

import hashlib
import math
from collections.abc import AsyncIterator

import httpx
import pytest
import torch
from policy_bytes import checkpoint_bytes
from test_hotswap_validation import BAD

from swarmcore import load_scenario
from swarmctl.api.auth import BindRefused
from swarmctl.api.host import EngagementHost
from swarmctl.api.plane import ControlPlane, ControlPlaneConfig
from swarmctl.hotswap import builtin_record

torch.set_num_threads(1)
pytestmark = pytest.mark.timeout(120)
SC = load_scenario("5v2")
TOKEN = "s3cret-token"
OCTET = {"content-type": "application/octet-stream"}
AUTH = {"authorization": f"Bearer {TOKEN}"}


async def _plane(**kw: object) -> ControlPlane:
    cfg = ControlPlaneConfig(api_port=0, token=kw.pop("token", TOKEN), **kw)  # type: ignore[arg-type]
    return ControlPlane(EngagementHost(SC), builtin_record("heuristic", SC), cfg)


@pytest.fixture
async def client() -> AsyncIterator[httpx.AsyncClient]:
    async with await _plane() as plane, httpx.AsyncClient(base_url=plane.url, timeout=30) as c:
        yield c


async def test_health_and_openapi(client: httpx.AsyncClient) -> None:
    r = await client.get("/health")
    assert r.status_code == 200 and r.json()["status"] == "ok"
    paths = (await client.get("/openapi.json")).json()["paths"]
    for path, method in [
        ("/health", "get"), ("/status", "get"), ("/vehicles", "get"), ("/engagements", "post"),
        ("/engagements/current/stop", "post"), ("/policy", "get"), ("/policy", "put"),
        ("/policy/rollback", "post"), ("/metrics", "get"),
    ]:
        assert method in paths[path], (path, method)
    put = paths["/policy"]["put"]
    assert "application/octet-stream" in put["requestBody"]["content"]
    assert {"400", "409", "413", "415", "422", "401", "403"} <= set(put["responses"])


@pytest.mark.parametrize(
    ("method", "path"),
    [("put", "/policy"), ("post", "/policy/rollback"), ("post", "/engagements"),
     ("post", "/engagements/current/stop")],
)
async def test_mutating_calls_need_the_token(
    client: httpx.AsyncClient, method: str, path: str
) -> None:
    r = await client.request(method, path, content=b"x", headers=OCTET)
    assert r.status_code == 401 and r.json()["error"] == "unauthorized"
    assert r.headers["www-authenticate"] == "Bearer"
    r = await client.request(
        method, path, content=b"x", headers=OCTET | {"authorization": "Bearer nope"}
    )
    assert r.status_code == 403 and r.json()["error"] == "forbidden"
    basic = OCTET | {"authorization": "Basic x"}
    r = await client.request(method, path, content=b"x", headers=basic)
    assert r.status_code == 401
    # Reading needs no token.
    assert (await client.get("/policy")).status_code == 200


async def test_good_upload_then_rollback(client: httpx.AsyncClient) -> None:
    first = (await client.get("/policy")).json()
    assert first["id"] == "builtin:heuristic" and first["history"] == []
    data = checkpoint_bytes(SC, seed=7)
    r = await client.put("/policy", content=data, headers=OCTET | AUTH)
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["id"] == hashlib.sha256(data).hexdigest()
    assert body["metadata"]["algo"] == "brnn" and body["source"] == "upload"
    assert body["previous_id"] == "builtin:heuristic"
    assert math.isfinite(body["loaded_at_unix_s"])
    assert [h["action"] for h in body["history"]] == ["swap"]
    status = (await client.get("/status")).json()
    assert status["policy_id"] == body["id"] and status["swaps"] == 1
    assert status["engagement"]["state"] == "idle"
    r = await client.post("/policy/rollback", headers=AUTH)
    assert r.status_code == 200 and r.json()["id"] == "builtin:heuristic"
    assert [h["action"] for h in r.json()["history"]] == ["swap", "rollback"]


async def test_rollback_with_nothing_to_roll_back(client: httpx.AsyncClient) -> None:
    r = await client.post("/policy/rollback", headers=AUTH)
    assert r.status_code == 409 and r.json()["error"] == "nothing_to_roll_back"


@pytest.mark.parametrize("case", sorted(BAD))
async def test_bad_upload_is_refused_and_changes_nothing(
    client: httpx.AsyncClient, case: str
) -> None:
    make, cls, status, words = BAD[case]
    before = (await client.get("/policy")).json()
    r = await client.put("/policy", content=make(), headers=OCTET | AUTH)
    assert r.status_code == status, r.text
    assert r.json()["error"] == cls.code
    assert words.lower() in r.json()["reason"].lower()
    assert (await client.get("/policy")).json() == before
    metrics = (await client.get("/metrics")).text
    assert f'swarmctl_policy_upload_rejections_total{{reason="{cls.code}"}} 1.0' in metrics


async def test_wrong_content_type(client: httpx.AsyncClient) -> None:
    r = await client.put(
        "/policy", content=checkpoint_bytes(SC), headers=AUTH | {"content-type": "text/plain"}
    )
    assert r.status_code == 415 and r.json()["error"] == "unsupported_media_type"


async def test_upload_above_the_limit_is_413() -> None:
    async with await _plane(max_upload_bytes=4096) as plane, httpx.AsyncClient(
        base_url=plane.url
    ) as c:
        r = await c.put("/policy", content=checkpoint_bytes(SC), headers=OCTET | AUTH)
        assert r.status_code == 413 and r.json()["error"] == "too_large"
        assert plane.policies.current.id == "builtin:heuristic"


async def test_engage_mode_refuses_to_start_engagements(client: httpx.AsyncClient) -> None:
    r = await client.post("/engagements", json={"scenario": "5v2"}, headers=AUTH)
    assert r.status_code == 409 and "swarmctl serve" in r.json()["reason"]
    r = await client.post("/engagements/current/stop", headers=AUTH)
    assert r.status_code == 409 and r.json()["error"] == "no_engagement"


async def test_metrics_text(client: httpx.AsyncClient) -> None:
    await client.put("/policy", content=checkpoint_bytes(SC), headers=OCTET | AUTH)
    r = await client.get("/metrics")
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/plain")
    assert 'swarmctl_policy_swaps_total{action="swap"} 1.0' in r.text
    assert "swarmctl_engagement_running 0.0" in r.text


def test_non_loopback_without_token_is_refused() -> None:
    with pytest.raises(BindRefused, match=r"0\.0\.0\.0"):
        ControlPlane(
            EngagementHost(SC),
            builtin_record("heuristic", SC),
            ControlPlaneConfig(api_host="0.0.0.0", api_port=0, token=None),
        )


async def test_loopback_without_token_is_open() -> None:
    async with await _plane(token=None) as plane, httpx.AsyncClient(base_url=plane.url) as c:
        r = await c.put("/policy", content=checkpoint_bytes(SC), headers=OCTET)
        assert r.status_code == 200
