"""The lockstep virtual clock: ordering, timeouts, holds, datagrams in flight, and whole
engagements that come out the same for the same seed."""

from __future__ import annotations

import asyncio
import json
import math
import os
import sys
from pathlib import Path

import pytest
from conftest import LOCKSTEP

from policy.registry import resolve_policy
from swarmcore.clock import ScaledClock, VirtualClock
from swarmcore.scenario import load_scenario
from swarmctl.embedded import fly_embedded
from swarmctl.engagement import EngagementConfig
from swarmctl.record import TlogWriter


async def test_sleepers_wake_in_deadline_then_registration_order() -> None:
    clock = VirtualClock()
    order: list[tuple[str, float]] = []

    async def sleeper(name: str, until_s: float) -> None:
        await clock.sleep_until(until_s)
        order.append((name, clock.now()))

    tasks = [
        asyncio.create_task(sleeper("late", 2.0)),
        asyncio.create_task(sleeper("first", 0.3)),
        # 0.1 + 0.2 is not 0.3 in floating point: still the same instant, after "first"
        asyncio.create_task(sleeper("second", 0.1 + 0.2)),
        asyncio.create_task(sleeper("early", 0.1)),
    ]
    await asyncio.sleep(0)
    clock.start()
    await asyncio.gather(*tasks)
    await clock.stop()
    assert [n for n, _ in order] == ["early", "first", "second", "late"]
    assert order[-1][1] == 2.0 and clock.now() == 2.0


async def test_time_waits_for_work_and_for_datagrams_in_flight() -> None:
    """Time stands still while a callback chain runs and while a datagram between two
    lockstep endpoints has not arrived; a third party's traffic does not count."""
    clock = VirtualClock()
    loop = asyncio.get_running_loop()
    got: list[tuple[bytes, float]] = []

    class Rx(asyncio.DatagramProtocol):
        def datagram_received(self, data: bytes, addr: tuple[str, int]) -> None:
            clock.tally.received(addr)
            got.append((data, clock.now()))

    rx, _ = await loop.create_datagram_endpoint(Rx, local_addr=("127.0.0.1", 0))
    tx, _ = await loop.create_datagram_endpoint(
        asyncio.DatagramProtocol, local_addr=("127.0.0.1", 0)
    )
    for t in (rx, tx):
        clock.tally.add_endpoint(t.get_extra_info("sockname"))
    dest = rx.get_extra_info("sockname")
    clock.start()
    try:
        for k in range(20):
            await clock.sleep(0.1)
            tx.sendto(b"%d" % k, dest)
            clock.tally.sent(dest)
        await clock.sleep(0.1)
    finally:
        await clock.stop()
        rx.close()
        tx.close()
    # Every datagram arrived at the virtual instant it was sent: none lagged behind time.
    assert [d for d, _ in got] == [b"%d" % k for k in range(20)]
    assert [round(t, 6) for _, t in got] == [round(0.1 * (k + 1), 6) for k in range(20)]
    assert clock.tally.in_flight == 0 and clock.lost_datagrams == 0


async def test_two_lockstep_clocks_in_one_loop_both_run() -> None:
    """Each clock's driver waits for the loop to be idle: the other clock's driver is not
    work (two engagements in one process, e.g. one a test left flying)."""
    clocks = [VirtualClock(), VirtualClock()]
    for c in clocks:
        c.start()
    try:
        async with asyncio.timeout(10):
            await asyncio.gather(*(c.sleep(5.0) for c in clocks))
    finally:
        for c in clocks:
            await c.stop()
    assert [c.now() for c in clocks] == [5.0, 5.0]


async def test_a_virtual_timeout_and_a_hold() -> None:
    clock = VirtualClock()
    clock.start()
    try:
        never = asyncio.Event()
        with pytest.raises(TimeoutError):
            async with clock.timeout(2.5):
                await never.wait()
        assert clock.now() == 2.5
        fired: list[float] = []
        clock.call_later(1.0, lambda: fired.append(clock.now()))
        with clock.hold():
            await asyncio.sleep(0.05)  # real work: the simulation must not run meanwhile
            assert clock.now() == 2.5 and fired == []
        await clock.sleep(2.0)
        assert fired == [3.5]
    finally:
        await clock.stop()


def test_bad_clock_settings_are_refused() -> None:
    with pytest.raises(ValueError, match="speedup"):
        ScaledClock(0.0)
    with pytest.raises(ValueError, match="speedup"):
        ScaledClock(math.inf)
    with pytest.raises(ValueError, match="stall_wall_s"):
        VirtualClock(stall_wall_s=0.0)
    for bad in (0.0, -2.0, math.inf, math.nan):
        with pytest.raises(ValueError, match=f"max_speedup must be .*, got {bad}"):
            VirtualClock(max_speedup=bad)


async def test_a_paced_clock_never_runs_ahead_of_its_speedup() -> None:
    """max_speedup=20: 2 simulated seconds of 0.1 s steps take at least 0.1 s of wall
    time, and the steps still come in order, one per deadline."""
    import time

    clock = VirtualClock(max_speedup=20.0)
    seen: list[float] = []
    clock.start()
    t0 = time.monotonic()
    try:
        for _ in range(20):
            await clock.sleep(0.1)
            seen.append(clock.now())
            # never ahead: the simulated time so far took at least its paced wall time
            assert time.monotonic() - t0 >= clock.now() / 20.0 - 1e-3
    finally:
        await clock.stop()
    assert [round(t, 6) for t in seen] == [round(0.1 * (k + 1), 6) for k in range(20)]
    assert clock.advances == 20


async def test_a_lost_datagram_cannot_freeze_the_clock() -> None:
    clock = VirtualClock(stall_wall_s=0.2)
    clock.tally.add_endpoint(("127.0.0.1", 9))
    clock.tally.sent(("127.0.0.1", 9))  # counted, never received
    clock.start()
    try:
        await clock.sleep(1.0)
    finally:
        await clock.stop()
    assert clock.lost_datagrams == 1 and clock.now() == 1.0


def _short(name: str, max_time_s: float) -> object:
    sc = load_scenario(name)
    return sc.model_copy(update={"timing": sc.timing.model_copy(update={"max_time_s": max_time_s})})


async def test_the_same_seed_flies_the_same_engagement(tmp_path: Path) -> None:
    """Lockstep: outcome, capture times, events, tick count and the tlog repeat exactly."""
    sc = load_scenario("3v1-fan")
    sc = sc.model_copy(update={"capture": sc.capture.model_copy(update={"radius_m": 150.0})})
    cfg = EngagementConfig(discover_timeout_s=3.0, position_timeout_s=3.0)
    runs = []
    for i in range(2):
        tlog = TlogWriter(tmp_path / f"{i}.tlog")
        try:
            r = await fly_embedded(
                sc, resolve_policy("brnn", sc), seed=3, speedup=LOCKSTEP, config=cfg, recorder=tlog
            )
        finally:
            tlog.close()
        runs.append(r)
    first, second = (tmp_path / f"{i}.tlog" for i in range(2))
    assert first.stat().st_size > 10_000
    assert first.read_bytes() == second.read_bytes()
    a, b = (r.as_dict() for r in runs)
    assert a["outcome"] == "captured", a["reason"]
    for key in ("outcome", "reason", "evaders", "duration_s", "held"):
        assert a[key] == b[key], key
    assert a["loop"]["ticks"] == b["loop"]["ticks"]
    assert a["loop"]["setpoints_sent"] == b["loop"]["setpoints_sent"]
    assert a["loop"]["deadline_misses"] == 0 and a["loop"]["overruns"] == 0
    assert [(e["t_s"], e["kind"], e["sysid"], e["text"]) for e in a["events"]] == [
        (e["t_s"], e["kind"], e["sysid"], e["text"]) for e in b["events"]
    ]


async def test_lockstep_is_never_stale_when_the_host_stalls() -> None:
    """A policy that blocks the process for longer than a tick: on the lockstep clock
    nothing is late and no pursuer ever goes stale."""
    import time

    sc = _short("3v1-fan", 6.0)
    slow = resolve_policy("heuristic", sc)
    act = slow.act

    def stalling(state: object) -> object:
        time.sleep(0.15)  # 1.5 ticks of wall time on every tick
        return act(state)  # type: ignore[arg-type]

    slow.act = stalling  # type: ignore[method-assign]
    cfg = EngagementConfig(discover_timeout_s=3.0, position_timeout_s=3.0)
    r = await fly_embedded(sc, slow, seed=1, speedup=LOCKSTEP, config=cfg)
    assert r.outcome == "timeout", r.reason
    assert r.loop["deadline_misses"] == 0 and r.loop["overruns"] == 0
    assert not [e for e in r.events if e.kind == "stale"]
    assert r.duration_s == pytest.approx(6.0, abs=0.2)


@pytest.mark.slow
@pytest.mark.timeout(600)
async def test_engage_5v2_speedup_max_is_the_same_engagement_twice() -> None:
    """The issue's target, as a user runs it: ``swarmctl engage --scenario 5v2 --speedup
    max --seed 3 --json`` twice (two processes, the shipped BRNN): the same outcome,
    capture times, duration, tick count, setpoints and events."""
    argv = ["engage", "--scenario", "5v2", "--speedup", "max", "--seed", "3", "--json"]
    runs = []
    for _ in range(2):
        proc = await asyncio.create_subprocess_exec(
            sys.executable, "-m", "swarmctl.cli", *argv,
            cwd=Path(__file__).resolve().parents[1],
            stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.PIPE,
            env={**os.environ, "COLUMNS": "250"},
        )  # fmt: skip
        out, err = await asyncio.wait_for(proc.communicate(), 280)
        assert proc.returncode == 0, err.decode()
        runs.append(json.loads(out))
    a, b = runs
    assert a["outcome"] == "captured" and a["policy"] == "brnn", a["reason"]
    for key in ("outcome", "reason", "evaders", "duration_s", "held", "events"):
        assert a[key] == b[key], key
    for key in ("ticks", "setpoints_sent", "deadline_misses", "overruns"):
        assert a["loop"][key] == b["loop"][key], key
    assert a["loop"]["deadline_misses"] == 0 and a["loop"]["ticks"] > 100
