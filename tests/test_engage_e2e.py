"""Whole engagements over loopback MAVLink against the mock SITL, on the lockstep clock
(simulated time moves only when both sides are done: nothing here depends on the host's
speed).

Faults are injected the way they happen in the field: a second ground station (a
pilot's) commands a vehicle, a telemetry stream is switched off with
SET_MESSAGE_INTERVAL, garbage and spoofed packets arrive on the bridge's port.
"""

from __future__ import annotations

import asyncio
import os
import socket
from typing import Any

import pytest
from conftest import LOCKSTEP
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from policy.registry import resolve_policy
from swarmcore.scenario import Scenario, load_scenario
from swarmctl.embedded import fly_embedded
from swarmctl.engagement import EngagementConfig

FAST = EngagementConfig(discover_timeout_s=3.0, position_timeout_s=3.0)


def _scenario(
    name: str = "3v1-fan", *, radius_m: float | None = None, max_time_s: float | None = None
) -> Scenario:
    """A built-in scenario with a wider capture radius / shorter limit: short flights."""
    sc = load_scenario(name)
    upd: dict[str, Any] = {}
    if radius_m is not None:
        upd["capture"] = sc.capture.model_copy(update={"radius_m": radius_m})
    if max_time_s is not None:
        upd["timing"] = sc.timing.model_copy(update={"max_time_s": max_time_s})
    return sc.model_copy(update=upd)


class PilotGcs:
    """Another ground station on the mock's shared port (sysid 250)."""

    def __init__(self, port: int) -> None:
        self.enc = mavlink2.MAVLink(None, srcSystem=250, srcComponent=190)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.addr = ("127.0.0.1", port)

    def command(self, sysid: int, command: int, *params: float) -> None:
        p = [float(x) for x in params] + [0.0] * (7 - len(params))
        msg = self.enc.command_long_encode(sysid, 1, command, 0, *p)
        buf = bytes(msg.pack(self.enc))
        self.enc.seq = (self.enc.seq + 1) % 256
        self.sock.sendto(buf, self.addr)

    def close(self) -> None:
        self.sock.close()


async def _when_engaged(bridge: Any) -> None:
    while not bridge.controller.engaged:
        await bridge.clock.sleep(0.1)


async def test_lifecycle_capture_and_hold_at_the_end() -> None:
    sc = _scenario(radius_m=150.0)
    seen: dict[str, Any] = {}

    def start(bridge: Any, sitl: Any) -> None:
        seen["sitl"] = sitl

    result = await fly_embedded(
        sc, resolve_policy("heuristic", sc), seed=3, speedup=LOCKSTEP, config=FAST, on_start=start
    )
    assert result.outcome == "captured", (result.reason, result.events)
    assert result.evaders[0]["id"] == 101 and result.evaders[0]["captured_at_s"] > 0
    kinds = [e.kind for e in result.events]
    assert kinds.index("discovered") < kinds.index("engaged") < kinds.index("captured")
    assert sorted(result.held) == [1, 2, 3]
    sitl = seen["sitl"]
    for sysid in (1, 2, 3):  # the vehicles themselves say they hold
        assert sitl.vehicle(sysid).mode.name == "AUTO.LOITER"
    # The mock judged the same capture on its true state.
    assert sitl.outcome.name == "CAPTURED"
    lp = result.loop
    assert lp["ticks"] > 0 and lp["latency_ms_p50"] is not None and lp["rate_hz"] == 10.0
    assert result.links["udpin:127.0.0.1:0"]["received"] > 0


async def test_learned_policy_flies_through_the_bridge() -> None:
    sc = _scenario(radius_m=150.0)
    policy = resolve_policy("brnn", sc)  # the checkpoint shipped for 3v1-fan
    result = await fly_embedded(sc, policy, seed=3, speedup=LOCKSTEP, config=FAST)
    assert result.policy == policy.name and result.loop["policy_errors"] == 0
    assert result.outcome in ("captured", "escaped", "timeout"), result.reason
    assert sorted(result.held) == [1, 2, 3]


async def test_timeout_ends_with_hold() -> None:
    sc = _scenario(max_time_s=4.0)
    result = await fly_embedded(
        sc, resolve_policy("heuristic", sc), seed=1, speedup=LOCKSTEP, config=FAST
    )
    assert result.outcome == "timeout"
    assert result.duration_s == pytest.approx(4.0, abs=0.5)
    assert sorted(result.held) == [1, 2, 3]


async def test_vehicle_that_never_answers_is_named() -> None:
    sc = _scenario()
    result = await fly_embedded(
        sc,
        resolve_policy("heuristic", sc),
        speedup=LOCKSTEP,
        config=EngagementConfig(discover_timeout_s=1.0),
        pursuer_ids=[1, 2, 9],
    )
    assert result.outcome == "aborted"
    assert "9" in result.reason and "heartbeat" in result.reason
    assert result.held == []  # nothing was commanded, so nothing needed holding


async def test_pilot_takeover_releases_the_pursuer_for_good() -> None:
    sc = _scenario("5v2", max_time_s=12.0)
    pilots: list[PilotGcs] = []

    async def takeover(bridge: Any, sitl: Any) -> None:
        pilot = PilotGcs(sitl.gcs_local_port)
        pilots.append(pilot)

        async def later() -> None:
            await _when_engaged(bridge)
            await bridge.clock.sleep(2.0)
            # The pilot's GCS sends pursuer 2 home (AUTO.RTL: main 4, sub 5).
            pilot.command(2, mavlink2.MAV_CMD_DO_SET_MODE, 1, 4, 5)

        asyncio.get_running_loop().create_task(later())

    seen: dict[str, Any] = {}

    def start(bridge: Any, sitl: Any) -> Any:
        seen["sitl"] = sitl
        return takeover(bridge, sitl)

    try:
        result = await fly_embedded(
            sc,
            resolve_policy("heuristic", sc),
            seed=2,
            speedup=LOCKSTEP,
            config=FAST,
            on_start=start,
        )
    finally:
        for p in pilots:
            p.close()
    assert result.released == [2]
    ev = next(e for e in result.events if e.kind == "released")
    assert ev.sysid == 2 and "AUTO.RTL" in ev.text
    assert 2 not in result.held and sorted(result.held) == [1, 3, 4, 5]
    assert seen["sitl"].vehicle(2).mode.name == "AUTO.RTL"  # never switched back
    assert result.outcome in ("timeout", "captured", "escaped")


async def test_lost_vehicle_leaves_the_team_and_the_rest_fly_on() -> None:
    sc = _scenario("5v2", max_time_s=12.0)
    pilots: list[PilotGcs] = []

    async def silence(bridge: Any, sitl: Any) -> None:
        pilot = PilotGcs(sitl.gcs_local_port)
        pilots.append(pilot)
        # The bridge would ask for the stream again (test_startup checks that it does);
        # here it does not, so the stream stays off as a dead radio's would.
        bridge.streams.retry_s = float("inf")

        async def later() -> None:
            await _when_engaged(bridge)
            await bridge.clock.sleep(2.0)
            # Pursuer 4's position stream stops (a dead telemetry radio, in effect).
            pilot.command(
                4,
                mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL,
                mavlink2.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
                -1,
            )

        asyncio.get_running_loop().create_task(later())

    try:
        result = await fly_embedded(
            sc,
            resolve_policy("heuristic", sc),
            seed=4,
            speedup=LOCKSTEP,
            config=FAST,
            on_start=silence,
        )
    finally:
        for p in pilots:
            p.close()
    stale = [e for e in result.events if e.kind == "stale"]
    assert [e.sysid for e in stale] == [4]
    # No more setpoints: its own offboard-loss failsafe holds it (not a pilot: not
    # released); it would rejoin if its positions came back; held at the end.
    assert result.released == [] and 4 in result.held
    fs = next(e for e in result.events if e.kind == "failsafe")
    assert fs.sysid == 4 and "LOITER" in fs.text
    assert result.outcome in ("timeout", "captured", "escaped"), result.reason
    assert result.duration_s > 5.0  # the other four flew on


async def test_garbage_and_spoofed_packets_are_counted_and_survived() -> None:
    sc = _scenario(radius_m=150.0)
    tasks: list[asyncio.Task[None]] = []

    async def blast(bridge: Any, sitl: Any) -> None:
        port = bridge.links[0].local_address[1]
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        spoof = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
        stranger = mavlink2.MAVLink(None, srcSystem=42, srcComponent=1)

        async def loop() -> None:
            try:
                while True:
                    sock.sendto(os.urandom(64) + b"\xfd" + os.urandom(40), ("127.0.0.1", port))
                    for enc in (spoof, stranger):
                        hb = enc.heartbeat_encode(2, 12, 129, 0, 4)
                        sock.sendto(bytes(hb.pack(enc)), ("127.0.0.1", port))
                    await asyncio.sleep(0.01)
            finally:
                sock.close()

        tasks.append(asyncio.get_running_loop().create_task(loop()))

    try:
        result = await fly_embedded(
            sc,
            resolve_policy("heuristic", sc),
            seed=3,
            speedup=LOCKSTEP,
            config=FAST,
            on_start=blast,
        )
    finally:
        for t in tasks:
            t.cancel()
    assert result.outcome == "captured", result.reason
    link = result.links["udpin:127.0.0.1:0"]
    assert link["garbage"] + link["bad_crc"] > 10
    assert link["dropped"] > 10 and result.registry["wrong_address"] == link["dropped"]
    assert 42 in result.registry["unknown_sysids"]


async def test_nacked_mode_change_stops_safely() -> None:
    # No setpoint stream before the switch: PX4 (and the mock) refuse OFFBOARD.
    sc = _scenario()
    cfg = EngagementConfig(discover_timeout_s=3.0, stream_before_s=0.0, mode_retries=0)
    result = await fly_embedded(sc, resolve_policy("heuristic", sc), speedup=LOCKSTEP, config=cfg)
    failed = [e for e in result.events if e.kind == "mode-failed"]
    assert failed and all("TEMPORARILY_REJECTED" in e.text for e in failed)
    if result.outcome == "aborted":
        assert "capture rule needs" in result.reason
    # Whatever was commanded is back in hold.
    assert sorted(result.held) == [1, 2, 3]


async def test_ardupilot_guided_with_guid_options() -> None:
    sc = _scenario(radius_m=150.0)
    seen: dict[str, Any] = {}
    result = await fly_embedded(
        sc,
        resolve_policy("heuristic", sc),
        seed=3,
        speedup=LOCKSTEP,
        config=FAST,
        autopilot="ardupilot",
        on_start=lambda b, s: seen.setdefault("sitl", s),
    )
    assert result.outcome == "captured", result.reason
    params = [e for e in result.events if e.kind == "param" and "GUID_OPTIONS" in e.text]
    assert len(params) == 3 and all("GUID_OPTIONS 0 -> 8" in e.text for e in params)
    for sysid in (1, 2, 3):
        assert seen["sitl"].vehicle(sysid).mode.name == "LOITER"


def _consecutive_free_ports(n: int) -> int:
    """A base port with ``n`` free consecutive UDP ports on loopback (PX4's 14540 + i)."""
    for base in range(31000, 60000, 97):
        socks = []
        try:
            for i in range(n):
                s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                socks.append(s)
                s.bind(("127.0.0.1", base + i))
            return base
        except OSError:
            continue
        finally:
            for s in socks:
                s.close()
    raise RuntimeError("no free port range")


async def test_one_link_per_vehicle_px4_layout() -> None:
    from sitl_mock.mavlink import MockSitl
    from swarmcore.clock import VirtualClock
    from swarmctl.bridge import Bridge
    from swarmctl.engagement import run_engagement

    sc = _scenario(radius_m=150.0)
    base = _consecutive_free_ports(sc.n_pursuers)
    clock = VirtualClock()
    api_urls = [f"udpin:127.0.0.1:{base + i}" for i in range(sc.n_pursuers)]
    async with MockSitl(sc, seed=3, clock=clock, gcs=None, api_base_port=base) as sitl:
        # The shared link (evaders) is reached by writing to it: udpout.
        urls = [f"udpout:127.0.0.1:{sitl.gcs_local_port}", *api_urls]
        bridge = Bridge(sc, urls, resolve_policy("heuristic", sc), clock=clock)
        async with bridge:
            clock.start()
            result = await run_engagement(bridge, FAST)
            await clock.stop()
            # Each pursuer speaks on two links (its own and the shared one); whichever
            # heartbeat came first bound it, and the copies on the other are dropped.
            for sysid in bridge.pursuer_ids:
                link = bridge.registry.vehicles[sysid].link
                assert str(link.url) in (urls[0], api_urls[sysid - 1])
            assert str(bridge.registry.vehicles[101].link.url).startswith("udpout:")
    assert result.outcome == "captured", result.reason
    assert sum(v["dropped"] for v in result.links.values()) > 0
