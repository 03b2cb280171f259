"""``swarmctl serve``'s control plane end to end: an engagement against the embedded mock
SITL started over REST, a hot swap mid-flight, MQTT events on a real mosquitto (stopped
and restarted mid-engagement), and a stop that holds every pursuer.

The engagement flies in lockstep paced to 4x real time: never stale on a loaded host, and
never over before the test has said what it says to it in real time."""

from __future__ import annotations

import asyncio
from collections.abc import Awaitable, Callable, Iterator
from typing import Any

import httpx
import pytest
import torch
from mosquitto import Mosquitto, running_broker
from policy_bytes import checkpoint_bytes
from test_hotswap_validation import _nan
from test_mqtt_publisher import FLEET, recording

from swarmcore import load_scenario
from swarmctl.api.host import EngagementHost
from swarmctl.api.launchers import embedded_launcher
from swarmctl.api.plane import ControlPlane, ControlPlaneConfig
from swarmctl.engagement import EngagementConfig
from swarmctl.hotswap import builtin_record
from swarmctl.protocol import CommandPolicy

torch.set_num_threads(1)
pytestmark = pytest.mark.timeout(120)
SC = load_scenario("3v1-fan")
AUTH = {"authorization": "Bearer T"}
OCTET = {"content-type": "application/octet-stream"} | AUTH
#: at most this many simulated seconds per wall second (lockstep all the same)
PACE = 4.0
FAST = EngagementConfig(
    discover_timeout_s=8.0, position_timeout_s=8.0, commands=CommandPolicy(timeout_s=4.0)
)


@pytest.fixture
def broker() -> Iterator[Mosquitto]:
    with running_broker() as b:
        yield b


def _event(kind: str) -> Callable[[str, dict], bool]:
    return lambda t, b: t.endswith("/events") and b["kind"] == kind


async def _until(get: Callable[[], Awaitable[Any]], pred: Callable[[Any], bool], what: str) -> Any:
    value: Any = None
    try:
        async with asyncio.timeout(60):
            while True:
                value = await get()
                if pred(value):
                    return value
                eng = value.get("engagement", {}) if isinstance(value, dict) else {}
                if eng.get("state") == "finished":
                    raise AssertionError(f"{what}: the engagement ended: {eng}")
                await asyncio.sleep(0.05)
    except TimeoutError:
        raise AssertionError(f"{what}: never; last {value}") from None


async def test_engagement_over_rest_with_swap_mqtt_outage_and_stop(
    broker: Mosquitto, paced_lockstep: Callable[[float], None]
) -> None:
    paced_lockstep(PACE)
    host = EngagementHost(SC, launcher=embedded_launcher(speedup="max", config=FAST))
    cfg = ControlPlaneConfig(
        api_port=0, token="T", mqtt_url=broker.url, fleet=FLEET, state_rate_hz=5.0
    )
    async with recording(broker) as rec, ControlPlane(
        host, builtin_record("heuristic", SC), cfg
    ) as plane, httpx.AsyncClient(base_url=plane.url, timeout=30) as c:

        async def status() -> dict[str, Any]:
            return (await c.get("/status")).json()

        r = await c.post("/engagements", json={"scenario": "3v1-fan", "seed": 2}, headers=AUTH)
        assert r.status_code == 202, r.text
        assert r.json()["state"] in ("starting", "running")
        r = await c.post("/engagements", json={}, headers=AUTH)
        assert r.status_code == 409 and "already" in r.json()["reason"]
        st = await _until(status, lambda s: s["engagement"]["state"] == "running", "running")
        assert st["engagement"]["scenario"] == SC.label
        vehicles = (await c.get("/vehicles")).json()
        assert [v["sysid"] for v in vehicles if v["role"] == "pursuer"] == [1, 2, 3]
        assert all(v["seen"] and v["pos_enu_m"] is not None for v in vehicles)
        pursuers = [v for v in vehicles if v["role"] == "pursuer"]
        assert all(v["in_team"] and v["mode"] == "OFFBOARD" for v in pursuers)
        await rec.wait_for(_event("engagement_started"))
        await rec.wait_for(lambda t, b: t.endswith("/vehicles/1/state"))

        # Hot swap mid-flight: validated on the live observations, flown from the next tick.
        data = checkpoint_bytes(SC, seed=5)
        r = await c.put("/policy", content=data, headers=OCTET)
        assert r.status_code == 200, r.text
        pid = r.json()["id"]
        st = await _until(status, lambda s: s["policy_applied"], "swap applied")
        assert st["engagement"]["policy"].startswith("brnn:") and st["policy_id"] == pid
        _, ev = await rec.wait_for(lambda t, b: t.endswith("/events") and b["kind"] == "swap")
        assert ev["policy_id"] == pid
        # A bad upload mid-flight: refused with its reason, the flying policy untouched.
        flying = host.controller().policy  # type: ignore[union-attr]
        r = await c.put("/policy", content=checkpoint_bytes(SC, tensor_edit=_nan), headers=OCTET)
        assert r.status_code == 422 and r.json()["error"] == "non_finite_weights"
        ticks = st["loop"]["ticks"]
        st = await _until(status, lambda s: s["loop"]["ticks"] > ticks + 3, "ticks after it")
        assert st["policy_id"] == pid and st["policy_applied"] and st["swaps"] == 1
        assert host.controller().policy is flying  # type: ignore[union-attr]

        await host.stop("the first part is done")  # no engagement left flying meanwhile
    # (the recorder's broker connection is gone with the block above; the plane too)
    # A second plane: the broker goes down mid-engagement and comes back.
    host = EngagementHost(SC, launcher=embedded_launcher(speedup="max", config=FAST))
    async with ControlPlane(host, builtin_record("heuristic", SC), cfg) as plane, httpx.AsyncClient(
        base_url=plane.url, timeout=30
    ) as c:

        async def status2() -> dict[str, Any]:
            return (await c.get("/status")).json()

        assert (await c.post("/engagements", headers=AUTH)).status_code == 202
        st = await _until(status2, lambda s: s["engagement"]["state"] == "running", "running")
        broker.stop()
        await _until(status2, lambda s: not s["mqtt"]["connected"], "mqtt down")
        ticks = st["loop"]["ticks"]
        data = checkpoint_bytes(SC, seed=9)
        r = await c.put("/policy", content=data, headers=OCTET)  # its event waits in the queue
        assert r.status_code == 200
        pid = r.json()["id"]
        st = await _until(status2, lambda s: s["loop"]["ticks"] > ticks + 20, "ticks go on")
        assert st["loop"]["policy_errors"] == 0
        broker.start()
        async with recording(broker) as rec:
            _, ev = await rec.wait_for(
                lambda t, b: t.endswith("/events") and b["kind"] == "swap" and b["policy_id"] == pid
            )
            await rec.wait_for(lambda t, b: t.endswith("/status") and b["state"] == "online")
            r = await c.post("/engagements/current/stop", headers=AUTH)
            assert r.status_code == 200, r.text
            info = r.json()
            assert info["state"] == "finished" and info["reason"] == "stopped over REST"
            kinds = [e["kind"] for e in info["events"]]
            assert kinds.count("hold") == SC.n_pursuers and kinds[-1] == "ended"
            await rec.wait_for(_event("engagement_ended"))
        assert (await c.post("/engagements/current/stop", headers=AUTH)).status_code == 409
        metrics = (await c.get("/metrics")).text
        assert "swarmctl_deadline_misses_total" in metrics
        assert "swarmctl_mqtt_connected 1.0" in metrics
