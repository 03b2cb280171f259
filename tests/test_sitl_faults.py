"""Faults the mock SITL injects, each seen through real sockets by a pymavlink GCS.

Short runs with speedup; every time below is simulated (message ``time_boot_ms`` or
the mock's clock), so the assertions hold however slowly the machine runs.
"""

from __future__ import annotations

import asyncio
import itertools
import math
from collections.abc import Callable
from typing import Any

import pytest
from sitl_helpers import SIM_SETPOINT_PERIOD_S as SIM_PERIOD_S
from sitl_helpers import Gcs, lockstep_fleet, stream_attitude
from typer.testing import CliRunner

from sitl_mock.mavlink import FaultConfig, GpsGlitch, KillWindow, MockSitl, SitlConfigError
from sitl_mock.mavlink.dialect import mavlink
from sitl_mock.mavlink.faults import FaultInjector
from swarmcore import load_scenario
from swarmcore.clock import ScaledClock, VirtualClock
from swarmctl.cli import app

SPEEDUP = 5.0
CUSTOM = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED


def _of(kind: str, sysid: int) -> Callable[[Any], bool]:
    return lambda m: m.get_type() == kind and m.get_srcSystem() == sysid


def _link_sums_add_up(sitl: MockSitl) -> None:
    for name, c in sitl.link_counters().items():
        parts = c.datagrams_accepted + c.datagrams_ignored + c.datagrams_bad + c.datagrams_lost
        assert c.datagrams_rx == parts, name


async def _collect_until(gcs: Gcs, sitl: MockSitl, sim_s: float) -> list[Any]:
    out: list[Any] = []
    while sitl.sim_time_s < sim_s:
        out += await gcs.collect(0.05)
    return out


# ------------------------------------------------------------ the model and its generator
def test_fault_config_reads_text_and_refuses_nonsense() -> None:
    cfg = FaultConfig(kill=["2@10-25", "3@40"], gps_glitch=["1@5:30"], loss_pct=10)
    assert cfg.kill == (
        KillWindow(system_id=2, start_s=10, end_s=25),
        KillWindow(system_id=3, start_s=40),
    )
    assert cfg.gps_glitch == (GpsGlitch(system_id=1, start_s=5, offset_m=30),)
    assert cfg.active and not FaultConfig().active
    assert FaultConfig.model_validate({"kill": "2@1-2"}).kill[0].end_s == 2
    for bad in (
        {"loss_pct": 120},
        {"loss_pct": float("nan")},
        {"latency_ms": -1},
        {"telemetry_rate_factor": 0},
        {"kill": ["2@10-5"]},
        {"kill": ["two@1"]},
        {"gps_glitch": ["1@5"]},
        {"gps_glitch": ["1@5:0"]},
        {"refuse_modes": [0]},
        {"lose": 5},  # unknown keys are refused
    ):
        with pytest.raises(ValueError):
            FaultConfig.model_validate(bad)
    sc = load_scenario("3v1-triangle")
    with pytest.raises(SitlConfigError) as exc:
        MockSitl(sc, faults={"kill": ["9@1"]})
    assert exc.value.option == "faults" and exc.value.value == [9]
    with pytest.raises(SitlConfigError) as exc:
        MockSitl(sc, faults={"refuse_modes": [101]})
    assert exc.value.option == "faults.refuse_modes"
    with pytest.raises(SitlConfigError) as exc:
        MockSitl(sc, faults={"loss_pct": "lots"})
    assert exc.value.option == "faults"


def test_the_injector_is_seeded_and_draws_in_simulated_time() -> None:
    cfg = FaultConfig(loss_pct=30, latency_ms=100, jitter_ms=40)
    clock = ScaledClock(4.0)
    a, b, c = (FaultInjector(cfg, s, clock) for s in (1, 1, 2))
    seq_a = [(a.lose(), a.delay_s()) for _ in range(200)]
    assert seq_a == [(b.lose(), b.delay_s()) for _ in range(200)]
    assert seq_a != [(c.lose(), c.delay_s()) for _ in range(200)]
    delays = [d for _, d in seq_a]
    # 100 +- 40 simulated ms, whatever the speedup, and really jittered.
    assert all(0.06 - 1e-9 <= d <= 0.14 + 1e-9 for d in delays)
    assert max(delays) - min(delays) > 0.04
    assert 0.15 < sum(lost for lost, _ in seq_a) / 200 < 0.45
    # Per channel, datagrams stay in order unless reordering is asked for (one datagram
    # per simulated millisecond on a clock that only moves when told to).
    still = VirtualClock()
    fifo = FaultInjector(FaultConfig(latency_ms=100, jitter_ms=80), 1, still)
    dues = []
    for i in range(100):
        still._now_s = i * 0.001
        dues.append(still.now() + fifo.delay_s("link"))
    assert all(b > a for a, b in itertools.pairwise(dues))
    netem = FaultInjector(FaultConfig(latency_ms=100, jitter_ms=80, reorder=True), 1, still)
    dues = []
    for i in range(100):
        still._now_s = i * 0.001
        dues.append(still.now() + netem.delay_s("link"))
    assert any(b < a for a, b in itertools.pairwise(dues))
    # The config's own seed wins over the mock's.
    own = FaultConfig(loss_pct=30, seed=5)
    x, y = FaultInjector(own, 1, clock), FaultInjector(own, 2, clock)
    assert [x.lose() for _ in range(50)] == [y.lose() for _ in range(50)]


# ------------------------------------------------------------ faults on real sockets
async def test_packet_loss_in_both_directions() -> None:
    # Paced lockstep, every wait a condition: the counts are the fault's, never a loaded
    # host's late reads (a 0.3 s wall-clock read once caught 5 answers of about 30).
    faults = FaultConfig(loss_pct=50, seed=3)
    async with lockstep_fleet("3v1-triangle", max_speedup=SPEEDUP, faults=faults) as (sitl, gcs):
        rx0 = sitl.link_counters()["gcs"].datagrams_rx
        for _ in range(120):
            gcs.mav.command_long_send(1, 1, 31010, 0, 0, 0, 0, 0, 0, 0, 0)
            await asyncio.sleep(0.002)
        async with asyncio.timeout(30):  # every request taken in (lost ones too)
            while sitl.link_counters()["gcs"].datagrams_rx < rx0 + 120:
                await asyncio.sleep(0.005)
        # Answered as they came in: every surviving answer is in the GCS's socket now.
        acks = sum(m.get_type() == "COMMAND_ACK" for m in gcs.drain())
        # Each request and each answer survives with probability 1/2: about 30 of 120.
        assert 8 <= acks <= 60
        c = sitl.link_counters()["gcs"]
        assert 30 <= c.datagrams_lost <= 90
        assert c.tx_lost > 0
        assert 0.35 < c.tx_lost / (c.tx_lost + c.datagrams_tx) < 0.65
        _link_sums_add_up(sitl)


async def test_latency_delays_every_answer_on_the_simulated_clock() -> None:
    faults = FaultConfig(latency_ms=300, jitter_ms=50)
    async with lockstep_fleet("3v1-triangle", max_speedup=SPEEDUP, faults=faults) as (sitl, gcs):
        rtts = []
        for _ in range(3):
            t0 = sitl.clock.now()
            assert await gcs.command(1, 31010) == mavlink.MAV_RESULT_UNSUPPORTED
            rtts.append(sitl.clock.now() - t0)
        # Out and back, 300 +- 50 simulated ms each way.
        assert min(rtts) >= 2 * 0.250
        f = sitl.counters()["faults"]
        assert f["delayed_rx"] >= 3 and f["delayed_tx"] > 0
        # Jitter without reordering: each vehicle's telemetry arrives in order (read over
        # 1.5 simulated seconds: a condition on the mock's clock, not a wall-clock read).
        msgs = await _collect_until(gcs, sitl, sitl.sim_time_s + 1.5)
        for sid in (1, 2, 3, 101):
            t = [m.time_boot_ms for m in msgs if _of("GLOBAL_POSITION_INT", sid)(m)]
            assert len(t) >= 3 and t == sorted(t)
        # The world kept stepping while datagrams waited: nothing blocked.
        assert sitl.sim_steps > 0


async def test_telemetry_rate_drop_from_a_given_time() -> None:
    # On a paced lockstep clock: no stream slot is dropped because the host stalled, so
    # the counts in simulated time (time_boot_ms) are exact, whatever the load.
    faults = FaultConfig(telemetry_rate_factor=0.25, telemetry_rate_from_s=2.0)
    async with lockstep_fleet("3v1-triangle", max_speedup=SPEEDUP, faults=faults) as (sitl, gcs):
        msgs = await _collect_until(gcs, sitl, 6.5)
    pos = [m.time_boot_ms / 1000 for m in msgs if _of("GLOBAL_POSITION_INT", 1)(m)]
    hb = [m for m in msgs if _of("HEARTBEAT", 1)(m)]
    before = sum(0.5 <= t < 1.5 for t in pos)  # 10 Hz
    after = sum(3.0 <= t < 6.0 for t in pos)  # 2.5 Hz
    assert 9 <= before <= 11, pos
    assert 6 <= after <= 9, pos
    assert len(hb) >= 5  # heartbeats keep their rate


async def test_a_dead_vehicle_goes_silent_deaf_and_comes_back() -> None:
    faults = FaultConfig(kill=["2@1.0-3.0"])  # lockstep: the windows exact in sim time
    async with lockstep_fleet("3v1-triangle", max_speedup=SPEEDUP, faults=faults) as (sitl, gcs):
        await gcs.wait_heartbeat(2)
        msgs = await _collect_until(gcs, sitl, 1.5)
        # Dead: a command gets no answer, while pursuer 1 still answers.
        gcs.mav.command_long_send(2, 1, 31010, 0, 0, 0, 0, 0, 0, 0, 0)
        assert await gcs.command(1, 31010) == mavlink.MAV_RESULT_UNSUPPORTED
        msgs += await _collect_until(gcs, sitl, 4.5)
        assert not any(_of("COMMAND_ACK", 2)(m) for m in msgs)
        assert await gcs.command(2, 31010) == mavlink.MAV_RESULT_UNSUPPORTED  # back again
    t2 = [m.time_boot_ms / 1000 for m in msgs if _of("GLOBAL_POSITION_INT", 2)(m)]
    t1 = [m.time_boot_ms / 1000 for m in msgs if _of("GLOBAL_POSITION_INT", 1)(m)]
    assert any(t < 1.0 for t in t2) and any(t >= 3.0 for t in t2)
    assert not any(1.0 <= t < 3.0 for t in t2)
    assert any(1.0 <= t < 3.0 for t in t1)
    f = sitl.counters()["faults"]
    assert f["dead_rx"] >= 1 and f["dead_tx"] > 0


async def test_a_dead_link_in_offboard_trips_the_vehicles_own_failsafe() -> None:
    """PX4's COM_OF_LOSS_T: setpoints stop arriving, the vehicle holds by itself."""
    # Lockstep, the setpoints timed on its clock: only the dead link can starve them.
    faults = FaultConfig(kill=["1@4.0"])
    async with lockstep_fleet("3v1-triangle", max_speedup=2.0, faults=faults) as (sitl, gcs):
        stream = asyncio.create_task(
            stream_attitude(gcs, 1, [1.0, 0.0, 0.0, 0.0], 0.5, SIM_PERIOD_S, clock=sitl.clock)
        )
        try:
            await asyncio.sleep(0.1)
            result = await gcs.command(1, mavlink.MAV_CMD_DO_SET_MODE, CUSTOM, 6, 0)
            assert result == mavlink.MAV_RESULT_ACCEPTED
            assert sitl.sim_time_s < 4.0 and sitl.vehicle(1).mode.name == "OFFBOARD"
            while sitl.sim_time_s < 4.0 + 1.0 + 0.5:  # kill + COM_OF_LOSS_T + margin
                await asyncio.sleep(0.05)
        finally:
            stream.cancel()
        assert sitl.vehicle(1).mode.name == "AUTO.LOITER"
        assert sitl.vehicle(1).counters.failsafes == 1
        assert sitl.counters()["faults"]["dead_rx"] > 0


async def test_a_vehicle_that_refuses_mode_changes() -> None:
    # Lockstep, the setpoints timed on its clock: a refusal is the fault's, never a
    # stream a loaded host let go stale.
    faults = FaultConfig(refuse_modes=[2])
    async with lockstep_fleet("3v1-triangle", max_speedup=SPEEDUP, faults=faults) as (sitl, gcs):
        await gcs.wait_heartbeat(2)
        streams = [
            asyncio.create_task(
                stream_attitude(gcs, sid, [1.0, 0.0, 0.0, 0.0], 0.5, SIM_PERIOD_S, clock=sitl.clock)
            )
            for sid in (1, 2)
        ]
        try:
            await asyncio.sleep(0.1)
            refused = mavlink.MAV_RESULT_TEMPORARILY_REJECTED
            assert await gcs.command(2, mavlink.MAV_CMD_DO_SET_MODE, CUSTOM, 6, 0) == refused
            assert await gcs.command(2, mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH) == refused
            accepted = mavlink.MAV_RESULT_ACCEPTED
            assert await gcs.command(1, mavlink.MAV_CMD_DO_SET_MODE, CUSTOM, 6, 0) == accepted
        finally:
            for t in streams:
                t.cancel()
        assert sitl.vehicle(2).mode.name == "AUTO.LOITER"
        assert sitl.vehicle(1).mode.name == "OFFBOARD"
        assert sitl.counters()["fault_refusals"] == 2


async def test_a_gps_glitch_moves_the_reported_position_not_the_vehicle() -> None:
    faults = FaultConfig(gps_glitch=["1@1.0-3.0:50"])  # lockstep: no slot lost to a stall
    async with lockstep_fleet("3v1-triangle", max_speedup=SPEEDUP, faults=faults) as (sitl, gcs):
        msgs = await _collect_until(gcs, sitl, 2.0)
        truth_e, truth_n, _ = sitl.truth().p_pos[0, 0].tolist()
        msgs += await _collect_until(gcs, sitl, 4.0)
    local = [(m.time_boot_ms / 1000, m.y, m.x) for m in msgs if _of("LOCAL_POSITION_NED", 1)(m)]
    glob = [m for m in msgs if _of("GLOBAL_POSITION_INT", 1)(m)]

    def at(t_lo: float, t_hi: float) -> tuple[float, float]:
        pts = [(e, n) for t, e, n in local if t_lo <= t < t_hi]
        assert pts
        return pts[-1]

    e0, n0 = at(0.3, 1.0)
    e1, n1 = at(1.3, 3.0)
    e2, n2 = at(3.2, 4.0)
    assert math.hypot(e1 - e0, n1 - n0) == pytest.approx(50.0, abs=3.0)
    assert math.hypot(e2 - e0, n2 - n0) < 3.0  # the glitch ended
    # The world's truth never jumped: the vehicle holds where it was.
    assert math.hypot(truth_e - e0, truth_n - n0) < 3.0
    # GLOBAL_POSITION_INT jumps as much (about 50 m of latitude/longitude).
    lat = {round(m.time_boot_ms / 100): (m.lat, m.lon) for m in glob}
    early = next(v for k, v in lat.items() if 3 <= k < 10)
    mid = next(v for k, v in lat.items() if 13 <= k < 30)
    dn = (mid[0] - early[0]) * 1e-7 * 111_320
    de = (mid[1] - early[1]) * 1e-7 * 111_320 * math.cos(math.radians(early[0] * 1e-7))
    assert math.hypot(de, dn) == pytest.approx(50.0, abs=3.0)


def test_cli_fault_and_signing_options_are_checked(tmp_path: Any) -> None:
    runner = CliRunner()
    cases = [
        (["--loss", "150"], "--loss"),
        (["--kill-vehicle", "2@5-1"], "--kill-vehicle"),
        (["--gps-glitch", "1@5"], "--gps-glitch"),
        (["--refuse-modes", "101"], "refuse_modes"),
        (["--kill-vehicle", "9@1"], "no vehicle"),
        (["--signing-key", str(tmp_path / "none.key")], "--signing-key"),
    ]
    for extra, text in cases:
        r = runner.invoke(app, ["sitl", "--scenario", "3v1-fan", "--duration-s", "1", *extra])
        assert r.exit_code != 0, extra
        assert text in r.output.replace("\n", " "), (extra, r.output)
