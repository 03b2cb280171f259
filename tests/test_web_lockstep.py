"""A lockstep engagement (``"speedup": "max"``, started over REST) in the web view's
stream: every frame is strict JSON (the lockstep clock's speedup is infinite, and
``json.dumps`` would write it as ``Infinity``, which a browser's JSON.parse refuses)."""

from __future__ import annotations

import asyncio
import json
from typing import Any

import httpx
import pytest
import torch

from swarmcore import load_scenario
from swarmctl.api.host import EngagementHost
from swarmctl.api.launchers import embedded_launcher
from swarmctl.api.plane import ControlPlane, ControlPlaneConfig
from swarmctl.engagement import EngagementConfig
from swarmctl.hotswap import builtin_record

torch.set_num_threads(1)
pytestmark = pytest.mark.timeout(180)
SC = load_scenario("3v1-fan")
AUTH = {"authorization": "Bearer T"}


def _strict(text: str) -> Any:
    def refuse(name: str) -> Any:
        raise ValueError(f"not JSON: {name}")

    return json.loads(text, parse_constant=refuse)


async def test_a_lockstep_engagement_started_over_rest_streams_strict_json() -> None:
    host = EngagementHost(SC, launcher=embedded_launcher(config=EngagementConfig()))
    cfg = ControlPlaneConfig(api_port=0, token="T")
    async with (
        ControlPlane(host, builtin_record("heuristic", SC), cfg) as plane,
        httpx.AsyncClient(base_url=plane.url, timeout=60) as c,
    ):
        r = await c.post("/engagements", json={"speedup": "max", "seed": 2}, headers=AUTH)
        assert r.status_code == 202, r.text
        seen = None
        async with asyncio.timeout(120), c.stream("GET", "/web/stream") as s:
            async for line in s.aiter_lines():
                if not line.startswith("data: "):
                    continue
                f = _strict(line[6:])
                if f["engagement"]["state"] in ("running", "finished") and f.get("loop"):
                    seen = f
                    break
        assert seen is not None and seen["loop"]["speedup"] == "max", seen
        # The lockstep engagement runs to its own end as fast as the host allows.
        async with asyncio.timeout(150):
            while host.flying:
                await asyncio.sleep(0.1)
        info = (await c.get("/status")).json()["engagement"]
        assert info["state"] == "finished", info
        assert info["outcome"] in ("captured", "escaped", "timeout"), info
