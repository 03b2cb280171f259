"""The bridge follows the vehicles' clock on real links (swarmctl.vehicle_clock).

A fit on synthetic stamps (rate, jitter, reboot, continuity); then ``swarmctl sitl`` run
in its own process on its own wall clock at speedup 2, the bridge on a VehicleClock that
starts at 1.0: it fits the mock's time_boot_ms and flies the policy at 10 Hz of the mock's
time. The mock in a process of its own keeps its streams on time on a loaded host (in
the bridge's process the two share one event loop's CPU), and the checks are on rates
over seconds of the vehicles' time, which delayed datagrams move by little.

Speedup 2, not more: the mock's clock is the wall clock scaled, so a mock starved of CPU
skips stream slots rather than slowing its time (a real SITL slows down instead). At
speedup 3 and load 10 (two busy processes beside other work) the bridge measured 2.4-2.8
Hz of the 10 Hz it asked for and a parameter read went unanswered for 3 wall seconds,
twice: both processes starved, and the bridge reported what came, in the vehicles' time
(its fit was 2.98-3.02), as it should. A wall second at 2x is a third less work for both.
"""

from __future__ import annotations

import asyncio
import sys
from pathlib import Path

import numpy as np
import pytest

from policy.registry import resolve_policy
from swarmcore.scenario import load_scenario
from swarmctl.bridge import Bridge
from swarmctl.engagement import EngagementConfig, run_engagement
from swarmctl.protocol import CommandPolicy
from swarmctl.spec import EngagementSpec, SpecError
from swarmctl.vehicle_clock import VehicleClock

ROOT = Path(__file__).resolve().parents[1]


def test_the_fitted_rate_follows_the_stamps_through_jitter_and_a_reboot() -> None:
    clock = VehicleClock(1.0)
    rng = np.random.default_rng(3)
    wall0 = clock._wall_base
    t_prev = clock.now()
    for k in range(200):  # 10 Hz of wall time for 20 s, the vehicle at 3x, 0-80 ms late
        wall = wall0 + 0.1 * k
        clock.observe(1, round(3000 * 0.1 * k), wall + rng.uniform(0.0, 0.08))
        clock.observe(2, round(3000 * 0.1 * k) + 5000, wall + rng.uniform(0.0, 0.08))
    assert clock.speedup == pytest.approx(3.0, rel=0.03)
    assert clock.rates[1] == pytest.approx(3.0, rel=0.03)
    assert clock.rebases >= 1
    assert clock.now() >= t_prev  # continuous through its rebases
    # Vehicle 1 reboots: its fit starts again, from its new stamps only.
    clock.observe(1, 100, wall0 + 20.0)
    assert 1 not in clock.rates
    summary = clock.summary()
    assert summary["initial_speedup"] == 1.0 and summary["speedup"] == pytest.approx(3, rel=0.03)


def test_connect_takes_a_speedup_but_not_lockstep() -> None:
    spec = EngagementSpec.build({"vehicles": {"connect": ["udpin:0.0.0.0:14550"]}, "speedup": 5})
    assert spec.speedup == 5.0
    with pytest.raises(SpecError, match="speedup"):
        EngagementSpec.build({"vehicles": {"connect": ["udpin:0.0.0.0:14550"]}, "speedup": "max"})


@pytest.mark.slow
async def test_the_bridge_flies_at_its_rate_in_the_time_of_a_sitl_at_speedup_2() -> None:
    """``swarmctl sitl --speedup 2`` in its own process (ArduPilot profile: streams only
    on request), the bridge here on a VehicleClock that starts at 1.0."""
    sc = load_scenario("3v1-fan")
    sc = sc.model_copy(update={"timing": sc.timing.model_copy(update={"max_time_s": 30.0})})
    clock = VehicleClock(1.0)
    bridge = Bridge(sc, ["udpin:127.0.0.1:0"], resolve_policy("heuristic", sc), clock=clock)
    async with bridge:
        port = bridge.links[0].local_address[1]
        proc = await asyncio.create_subprocess_exec(
            sys.executable, "-m", "swarmctl.cli", "sitl", "--scenario", "3v1-fan",
            "--autopilot", "ardupilot", "--speedup", "2", "--seed", "2", "--no-api-ports",
            "--gcs", f"udp:127.0.0.1:{port}", "--duration-s", "3000",
            cwd=ROOT, stdout=asyncio.subprocess.DEVNULL, stderr=asyncio.subprocess.DEVNULL,
        )  # fmt: skip
        try:
            # The mock's start-up takes wall seconds (imports); its replies, on a loaded
            # host, may take more than a second of its time (half of one of ours).
            cfg = EngagementConfig(
                discover_timeout_s=120.0, commands=CommandPolicy(timeout_s=3.0, attempts=3)
            )
            result = await run_engagement(bridge, cfg)
        finally:
            proc.terminate()
            await proc.wait()
    assert result.outcome in ("captured", "timeout", "escaped"), (result.reason, result.events)
    assert result.clock["speedup"] == pytest.approx(2.0, rel=0.15), result.clock
    assert all(r == pytest.approx(2.0, rel=0.15) for r in result.clock["rates"].values())
    assert result.clock["initial_speedup"] == 1.0 and result.clock["rebases"] >= 1
    # 10 Hz in the bridge's seconds, which are the vehicles' (the rates above): every
    # tick since the bridge started either ran or is counted as missed.
    loop = result.loop
    per_s = (loop["ticks"] + loop["deadline_misses"]) / result.events[-1].t_run_s
    assert per_s == pytest.approx(10.0, rel=0.15), loop
    # Its streams were asked for (SET_MESSAGE_INTERVAL, or the REQUEST_DATA_STREAM
    # fallback where a loaded host let the first answers come late) and flow at the
    # vehicles' 10 Hz in the bridge's seconds (not the 20 Hz of wall seconds), give or
    # take the datagrams a loaded host reads late.
    st = result.streams["1"]["GLOBAL_POSITION_INT"]
    assert st["via"] in ("SET_MESSAGE_INTERVAL", "REQUEST_DATA_STREAM"), st
    assert 5.0 <= st["measured_hz"] <= 12.0, st
