"""The hot-swap proof (issue 5): 100 swaps over REST during a running 5v2 engagement at
10 Hz, each flown from the tick after it was accepted, and every tick's setpoints
computed entirely by one policy.

The engagement flies on the paced lockstep clock (at most ``PACE`` times real time), held
still while each upload is read: on a loaded host the 100 swaps used to outlast the
real-time engagement (it ended, and the swaps went to no running controller: tick None).
Now they take the same hundred-odd ticks of simulated time however slow the host.

A tick listener recomputes, for every engaged tick, the actions of the policy the
controller flew that tick, and compares them bit for bit with what the tick sent; it
also checks that the policy flown before the swap would have sent something else, so a
tick mixing two policies could not pass unnoticed. Deadline misses are reported (the
figure with a no-swap baseline is ``bench/hotswap_proof.py``), not asserted: the test
machine is shared.
"""

from __future__ import annotations

import asyncio
from collections.abc import Callable
from typing import Any

import httpx
import pytest
import torch
from policy_bytes import checkpoint_bytes

from swarmcore import load_scenario
from swarmcore.clock import VirtualClock
from swarmcore.world import TeamState
from swarmctl.api.host import EngagementHost
from swarmctl.api.launchers import embedded_launcher
from swarmctl.api.plane import ControlPlane, ControlPlaneConfig
from swarmctl.engagement import EngagementConfig
from swarmctl.hotswap import builtin_record

torch.set_num_threads(1)
pytestmark = [pytest.mark.slow, pytest.mark.timeout(180)]
SC = load_scenario("5v2")
N_SWAPS = 100
#: the lockstep clock's pace: simulated seconds per wall second, at most
PACE = 2.0
OCTET = {"content-type": "application/octet-stream", "authorization": "Bearer T"}


class TickAudit:
    """A controller listener: per engaged tick, which policy flew and whether the actions
    the tick sent are exactly that policy's (recomputed on the same state)."""

    def __init__(self, ctl: Any) -> None:
        self.ctl = ctl
        self.ticks: list[tuple[int, int]] = []  # (tick index, policy serial)
        self.mismatches: list[int] = []
        self.ambiguous: list[int] = []  # swap ticks where old and new would agree
        self._serial: dict[int, int] = {}
        self._keep: list[Any] = []  # keeps every policy alive: ids are never reused
        self._last: Any = None

    def __call__(self, state: TeamState, act: torch.Tensor, _now_s: float) -> None:
        ctl = self.ctl
        if not ctl.engaged:
            return
        idx = ctl.stats.ticks - 1  # tick() counts the tick before it calls listeners
        pol = ctl.policy
        if id(pol) not in self._serial:
            self._serial[id(pol)] = len(self._keep)
            self._keep.append(pol)
        with torch.inference_mode():
            mine = ctl.bounds.clamp(pol.act(state))[0]
            if self._last is not None and self._last is not pol:
                theirs = ctl.bounds.clamp(self._last.act(state))[0]
                if torch.equal(mine, theirs):
                    self.ambiguous.append(idx)
        if not torch.equal(act, mine):
            self.mismatches.append(idx)
        self.ticks.append((idx, self._serial[id(pol)]))
        self._last = pol


async def test_100_swaps_at_10_hz_every_tick_one_policy(
    paced_lockstep: Callable[[float], None],
) -> None:
    paced_lockstep(PACE)
    datas = [checkpoint_bytes(SC, seed=s) for s in range(4)]  # four distinct networks
    host = EngagementHost(
        SC, launcher=embedded_launcher(speedup="max", config=EngagementConfig())
    )
    cfg = ControlPlaneConfig(api_port=0, token="T")
    async with ControlPlane(host, builtin_record("heuristic", SC), cfg) as plane, httpx.AsyncClient(
        base_url=plane.url, timeout=30
    ) as c:
        assert (await c.post("/engagements", headers=OCTET)).status_code == 202
        async with asyncio.timeout(90):
            while host.state != "running":
                await asyncio.sleep(0.05)
        ctl = host.controller()
        assert ctl is not None and ctl.rate_hz == 10.0
        audit = TickAudit(ctl)
        ctl.listeners.append(audit)
        async with asyncio.timeout(10):
            while not audit.ticks:  # the initial policy is audited before the first swap
                await asyncio.sleep(0.01)
        misses_before = ctl.stats.deadline_misses
        accepted: list[tuple[int, str]] = []  # (tick the swap was requested at, policy id)
        assert isinstance(ctl.clock, VirtualClock)
        for k in range(N_SWAPS):
            with ctl.clock.hold():  # simulated time stands still while the upload is read
                r = await c.put("/policy", content=datas[k % len(datas)], headers=OCTET)
            assert r.status_code == 200, r.text
            entry = r.json()["history"][-1]
            accepted.append((entry["tick"], entry["to_id"]))
            async with asyncio.timeout(30):  # flown from the next tick boundary
                while ctl.stats.ticks <= entry["tick"]:
                    await asyncio.sleep(0.01)
        last = ctl.stats.ticks
        async with asyncio.timeout(30):  # a few ticks after the last swap: still flying
            while ctl.stats.ticks < last + 3:
                await asyncio.sleep(0.01)
        assert host.state == "running", host.info()
        stats = ctl.stats.summary()
        stop = await c.post("/engagements/current/stop", headers=OCTET)
        assert stop.status_code == 200

    # Every engaged tick: the sent actions are exactly one policy's.
    assert len(audit.ticks) > N_SWAPS
    assert audit.mismatches == []
    assert audit.ambiguous == []
    assert stats["policy_errors"] == 0  # the fallback never flew a tick
    # Each swap took effect at the tick right after it was accepted.
    first_flown: dict[int, int] = {}
    prev = None
    for i, pid in sorted(audit.ticks):
        if pid != prev:
            first_flown[i] = pid
        prev = pid
    swap_ticks = sorted(first_flown)[1:]  # the first entry is the initial policy
    requested = [t for t, _ in accepted]
    assert len(swap_ticks) == N_SWAPS
    assert swap_ticks == requested
    idx = [i for i, _ in audit.ticks]
    assert idx == list(range(idx[0], idx[0] + len(idx)))  # every tick audited, once
    print(
        f"\n{N_SWAPS} swaps over {len(audit.ticks)} engaged ticks at {stats['rate_hz']} Hz: "
        f"deadline misses during the swaps {stats['deadline_misses'] - misses_before}, "
        f"latency p50 {stats['latency_ms_p50']} ms p99 {stats['latency_ms_p99']} ms, "
        f"jitter p99 {stats['jitter_ms_p99']} ms"
    )
