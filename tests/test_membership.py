"""Membership as the controller's API: the rules of who flies, and a stale pursuer that
leaves the team on the very tick its link goes stale (the check runs before the tick's
state is built): real UDP from a pymavlink peer, ticks on a clock the test moves."""

from __future__ import annotations

import asyncio
import socket
from typing import Any

import pytest
import torch
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from policy.registry import resolve_policy
from swarmcore.clock import ScaledClock
from swarmcore.frames import enu_to_geodetic
from swarmcore.scenario import load_scenario
from swarmcore.world import TeamState
from swarmctl.bridge import Bridge
from swarmctl.engagement import EngagementConfig
from swarmctl.engagement.lifecycle import Engagement
from swarmctl.membership import Membership, MembershipError, Status
from swarmctl.safety import SafetyConfig, SafetyLayer

torch.set_num_threads(1)


def test_membership_rules() -> None:
    m = Membership([1, 2, 3], 2)
    assert m.team == set() and not m.flying.any()
    m.include(1, 0.0)
    m.include(2, 0.0)
    assert m.flying.tolist() == [True, True, False] and m.team == {1, 2}
    assert m.exclude(2, "stale", 1.5) and m[2].reason == "stale" and m[2].since_s == 1.5
    assert not m.exclude(2, "failsafe", 2.0)  # already out: the first reason stands
    assert m[2].reason == "stale" and m.team == {1, 2} and m.flying.tolist()[1] is False
    m.begin_rejoin(2, 3.0)
    m.end_rejoin(2, 3.5)
    assert m.status(2) is Status.EXCLUDED
    m.start_streaming(3)
    m.release(3, "pilot", 4.0)
    assert 3 not in m.streaming and m.status(3) is Status.RELEASED
    with pytest.raises(MembershipError, match="released"):
        m.include(3, 5.0)
    with pytest.raises(MembershipError, match="released"):
        m.start_streaming(3)
    with pytest.raises(MembershipError, match="not a pursuer"):
        m.include(9, 0.0)
    with pytest.raises(ValueError):  # the views are read-only: only the methods change it
        m.flying[0] = False
    m.capture(1)
    assert m.playing.tolist() == [True, False]
    with pytest.raises(ValueError):
        m.playing[0] = False


class ManualClock(ScaledClock):
    """Simulated time that moves only when the test says so (host speed is irrelevant)."""

    def __init__(self) -> None:
        super().__init__(1.0)
        self.t = 100.0

    def now(self) -> float:
        return self.t

    async def sleep(self, sim_seconds: float, *, min_wall_s: float = 0.0) -> None:
        await asyncio.sleep(0)

    async def sleep_until(self, sim_deadline: float) -> None:
        await asyncio.sleep(0)


class Peer:
    """Three PX4 pursuers and a target on one pymavlink socket (real UDP on loopback)."""

    def __init__(self, dest: Any) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.dest = dest
        self.enc = {s: mavlink2.MAVLink(None, srcSystem=s, srcComponent=1) for s in IDS}

    def _send(self, sysid: int, msg: Any) -> None:
        enc = self.enc[sysid]
        self.sock.sendto(bytes(msg.pack(enc)), self.dest)
        enc.seq = (enc.seq + 1) % 256

    def heartbeat(self, sysid: int) -> None:
        offboard = 6 << 16
        self._send(sysid, self.enc[sysid].heartbeat_encode(2, 12, 129 | 128, offboard, 4))

    def position(self, sysid: int) -> None:
        lat, lon, alt = enu_to_geodetic(50.0 * sysid, 0.0, 100.0, SC.origin)
        enc = self.enc[sysid]
        self._send(
            sysid,
            enc.global_position_int_encode(
                0, round(lat * 1e7), round(lon * 1e7), round(alt * 1e3), 0, 0, 0, 0, 0
            ),
        )


IDS = (1, 2, 3, 101)
SC = load_scenario("3v1-fan")


async def _until(pred: Any) -> None:
    async with asyncio.timeout(10):
        while not pred():
            await asyncio.sleep(0.005)


async def test_a_stale_pursuer_leaves_the_team_on_the_very_tick_its_link_goes_stale() -> None:
    """The link check runs before the tick: the tick whose telemetry of pursuer 2 is stale
    flies without it, names it in the event log at that tick's time, and the tick that
    finds it lost sends it nothing; its return starts the rejoin on that tick too."""
    clock = ManualClock()
    bridge = Bridge(SC, ["udpin:127.0.0.1:0"], resolve_policy("heuristic", SC), clock=clock)
    ctl, tel = bridge.controller, bridge.telemetry
    ctl.safety = SafetyLayer(SC, ctl.bounds, SafetyConfig(enabled=False))
    link = bridge.links[0]
    await link.__aenter__()
    peer = Peer(link.local_address)
    try:
        for s in IDS:
            peer.heartbeat(s)
            peer.position(s)
        await _until(lambda: tel.stats.positions >= 4 and not bridge.registry.missing())
        eng = Engagement(bridge, EngagementConfig(), None)
        ctl.checks.append(eng.health.check)
        ctl.start_streaming(1, 2, 3)
        for s in (1, 2, 3):
            ctl.include(s)
        ctl.engage()
        # Per tick: (time, 2 in p_active, 2's status as the policy flew, setpoints sent)
        seen: list[tuple[float, bool, Status, int]] = []
        sent = [0]
        inner = ctl.policy

        class Watching:
            name = "watching"

            def act(self, state: TeamState) -> torch.Tensor:
                seen.append((clock.now(), bool(state.p_active[0, 1]), ctl.members.status(2), 0))
                return inner.act(state)

        ctl.policy = Watching()

        def on_tick(state: TeamState, act: torch.Tensor, now: float) -> None:
            seen[-1] = (*seen[-1][:3], ctl.stats.setpoints_sent - sent[0])
            sent[0] = ctl.stats.setpoints_sent

        ctl.listeners.append(on_tick)

        async def tick(*fresh: int) -> None:
            clock.t += ctl.period_s
            n = tel.stats.positions + len(fresh)
            for s in fresh:
                peer.position(s)
            await _until(lambda: tel.stats.positions >= n)
            ctl.tick()

        await tick(1, 2, 3, 101)
        assert seen[-1][1:] == (True, Status.ACTIVE, 3)
        t_last = clock.t  # 2's last position
        while clock.t - t_last <= tel.stale_after_s:
            assert seen[-1][2] is Status.ACTIVE
            await tick(1, 3, 101)
        # This tick is the first whose telemetry of 2 is stale: the policy flew it
        # without 2 (excluded before it was asked), 2 still got its level setpoint.
        now, in_state, status, n_sent = seen[-1]
        assert not in_state and status is Status.EXCLUDED and n_sent == 3
        (stale,) = [e for e in eng.result.events if e.kind == "stale"]
        assert stale.sysid == 2 and stale.t_s == pytest.approx(now - ctl.t_engage_s)
        assert eng.ctl.members[2].since_s == now
        # A heartbeat timeout later, lost: this very tick sends it no setpoint.
        while clock.t - now <= eng.cfg.heartbeat_timeout_s:
            assert seen[-1][3] == 3
            await tick(1, 3, 101)
        assert seen[-1][3] == 2 and 2 not in ctl.streaming
        assert [e.kind for e in eng.result.events][-1] == "lost"
        assert eng.team == {1, 2, 3}  # still counted until released
        # Back: a heartbeat and positions again; the tick that sees them starts its rejoin.
        peer.heartbeat(2)
        await _until(lambda: bridge.registry.vehicles[2].t_heartbeat_s > now)
        await tick(1, 2, 3, 101)
        assert seen[-1][2] is Status.REJOINING
        await _until(lambda: ctl.members.status(2) is Status.ACTIVE)  # already in OFFBOARD
        await tick(1, 2, 3, 101)
        assert seen[-1][1:] == (True, Status.ACTIVE, 3)
        assert [e.kind for e in eng.result.events][-1] == "rejoined"
    finally:
        peer.sock.close()
        await link.__aexit__(None, None, None)
