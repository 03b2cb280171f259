"""What the bridge does under the mock's injected faults, through the whole MAVLink loop.

- a pursuer's link dead for a while (``kill``): it leaves the team (the BRNN flies the
  smaller team), gets no more setpoints once lost, its own failsafe holds it; when the
  link is back it re-enters OFFBOARD and rejoins; each step is an event;
- a policy that raises, returns NaN or out-of-bound actions: each such tick is flown by
  the rule-based pursuer, counted by cause, with events; the engagement flies on;
- a tick that overruns its deadline: counted, and the next one starts on the schedule.
"""

from __future__ import annotations

import asyncio
import math
import time
from typing import Any

import numpy as np
import torch
from conftest import LOCKSTEP

from policy.registry import resolve_policy
from swarmcore.clock import ScaledClock
from swarmcore.faults import FaultConfig
from swarmcore.scenario import Scenario, load_scenario
from swarmcore.world import TeamState
from swarmctl.controller import Controller
from swarmctl.embedded import fly_embedded
from swarmctl.engagement import EngagementConfig
from swarmctl.registry import Registry
from swarmctl.telemetry import TelemetryStore

FAST = EngagementConfig(discover_timeout_s=5.0, position_timeout_s=5.0)


def _no_capture(name: str, max_time_s: float) -> Scenario:
    """A scenario whose engagement runs to its time limit (a capture radius of 1 cm)."""
    sc = load_scenario(name)
    return sc.model_copy(
        update={
            "capture": sc.capture.model_copy(update={"radius_m": 0.01}),
            "timing": sc.timing.model_copy(update={"max_time_s": max_time_s}),
        }
    )


class Recording:
    """Wraps a policy; records the team size each call saw."""

    def __init__(self, inner: Any) -> None:
        self.inner = inner
        self.name = inner.name
        self.algo = getattr(inner, "algo", None)
        self.team_sizes: list[int] = []

    def act(self, state: TeamState) -> torch.Tensor:
        self.team_sizes.append(int(state.p_pos.shape[1]))
        return self.inner.act(state)


async def test_a_dead_link_leaves_the_team_and_rejoins_when_it_comes_back() -> None:
    sc = _no_capture("3v1-triangle", 30.0)
    policy = Recording(resolve_policy("brnn", sc))
    ticks: list[tuple[float, bool, bool]] = []  # (t, 2 streamed, 2 in the team)

    def start(bridge: Any, sitl: Any) -> None:
        ctl = bridge.controller

        def on_tick(state: TeamState, act: torch.Tensor, now: float) -> None:
            if ctl.engaged:
                ticks.append((now, 2 in ctl.streaming, bool(state.p_active[0, 1])))

        ctl.listeners.append(on_tick)

    result = await fly_embedded(
        sc,
        policy,
        seed=3,
        speedup=LOCKSTEP,
        config=FAST,
        faults=FaultConfig(kill=("2@8-18",)),
        on_start=start,
    )
    assert result.outcome == "timeout", result.reason
    kinds = [(e.kind, e.sysid) for e in result.events if e.sysid == 2]
    # stale -> lost (no more setpoints) -> its failsafe's hold seen -> rejoined.
    # (in this order; a loaded machine may add a short stale/rejoined blip around it)
    want = iter(["stale", "lost", "failsafe", "rejoined"])
    nxt = next(want)
    for kind, _ in kinds:
        if kind == nxt:
            nxt = next(want, None)
            if nxt is None:
                break
    assert nxt is None, kinds
    assert "lost" in [k for k, _ in kinds]
    assert result.released == [] and 2 in result.held
    # The BRNN flew a 2-pursuer team while 2 was out, the full team before and after.
    sizes = policy.team_sizes
    assert 2 in sizes and sizes[-1] == 3 and sizes[0] == 3
    # While lost: out of the team and not streamed; after the rejoin both again.
    lost_ticks = [t for t in ticks if not t[1]]
    assert lost_ticks and all(not in_team for _, _, in_team in lost_ticks)
    assert ticks[-1][1] and ticks[-1][2]
    assert len(result.trajectory) > 0


class Faulty:
    """The rule-based pursuer, except every 7th tick raises, every 5th returns NaN and
    every 3rd returns a load factor of 50 g."""

    name = "faulty"

    def __init__(self, sc: Scenario) -> None:
        self.inner = resolve_policy("heuristic", sc)
        self.calls = 0

    def act(self, state: TeamState) -> torch.Tensor:
        self.calls += 1
        act = self.inner.act(state).clone()
        if self.calls % 7 == 0:
            raise RuntimeError("weights on fire")
        if self.calls % 5 == 0:
            act[0, 0, 0] = math.nan
        elif self.calls % 3 == 0:
            act[..., 2] = 50.0
        return act


async def test_a_failing_policy_hands_its_ticks_to_the_rule_based_pursuer() -> None:
    sc = _no_capture("3v1-triangle", 12.0)
    events: list[Any] = []
    result = await fly_embedded(
        sc, Faulty(sc), seed=1, speedup=LOCKSTEP, config=FAST, on_event=events.append
    )
    assert result.outcome == "timeout", result.reason
    lp = result.loop
    assert lp["policy_exceptions"] > 0 and lp["policy_nonfinite"] > 0
    assert lp["policy_out_of_bounds"] > 0
    assert lp["policy_errors"] == (
        lp["policy_exceptions"] + lp["policy_nonfinite"] + lp["policy_out_of_bounds"]
    )
    fallbacks = [e for e in events if e.kind == "fallback"]
    assert fallbacks and {"raised", "non-finite", "out-of-bound"} <= {
        w for e in fallbacks for w in ("raised", "non-finite", "out-of-bound") if w in e.text
    }
    assert result.released == [] and sorted(result.held) == [1, 2, 3]
    # Whatever the policy did, every position flown stayed finite.
    assert all(np.isfinite(p).all() for _, p, _ in result.trajectory)


class SlowOnce:
    """Blocks the loop for ``block_s`` wall seconds on its ``at``-th call."""

    name = "slow-once"

    def __init__(self, sc: Scenario, at: int, block_s: float) -> None:
        self.inner = resolve_policy("heuristic", sc)
        self.at, self.block_s, self.calls = at, block_s, 0

    def act(self, state: TeamState) -> torch.Tensor:
        self.calls += 1
        if self.calls == self.at:
            time.sleep(self.block_s)
        return self.inner.act(state)


async def test_an_overrunning_tick_is_counted_and_the_next_starts_on_schedule() -> None:
    sc = load_scenario("3v1-triangle")
    clock = ScaledClock(1.0)
    ids = [1, 2, 3]
    tel = TelemetryStore(sc.origin, ids, [101])
    reg = Registry(ids, [101], clock=clock, telemetry=tel)
    period_s = 0.05
    ctl = Controller(
        sc,
        SlowOnce(sc, at=5, block_s=2.6 * period_s),
        registry=reg,
        telemetry=tel,
        clock=clock,
        rate_hz=1.0 / period_s,
    )
    starts: list[float] = []
    ctl.listeners.append(lambda s, a, now: starts.append(now))
    ctl.engage()
    task = asyncio.create_task(ctl.run())
    async with asyncio.timeout(10):
        while len(starts) < 12:
            await asyncio.sleep(0.01)
    ctl.stop()
    await task
    st = ctl.stats
    assert st.overruns >= 1
    assert st.deadline_misses >= 2  # the slow tick ate at least two further deadlines
    # Every tick, the one after the overrun included, started at t0 + k * period (never
    # early, never bunched up: no two within half a period).
    t0 = starts[0]
    ks = [(t - t0) / period_s for t in starts]
    gaps = np.diff(starts)
    assert (gaps > 0.5 * period_s).all(), gaps
    # Deadlines were skipped, not made up for. Rounded: the first tick may itself start a
    # little after its slot (here 0.04 of a period on a loaded host), which shifts every k.
    assert round(max(ks)) >= len(starts) + 1
    # The tick after the slow one waited for its grid slot instead of starting at once.
    slow_end = starts[4] + 2.6 * period_s
    after = next(t for t in starts if t > starts[4])
    assert after >= slow_end - 1e-3
    # ... the first grid slot after the slow tick ended (t0 is the first tick's own,
    # slightly late start: a third of a period of slack for that).
    next_slot = t0 + math.ceil((slow_end - t0) / period_s) * period_s
    assert after >= next_slot - period_s / 3
