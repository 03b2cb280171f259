"""Grounded pursuers: the mock's grounded start, and ``--takeoff`` flying them up.

The mock (``MockSitl(grounded=True)``) starts every pursuer disarmed on the floor below
its deployment position; a ground station arms it, takes it off (MAV_CMD_NAV_TAKEOFF)
and flies it with position setpoints while the evaders wait. The bridge's take-off
(``EngagementConfig(takeoff=True)``) does exactly that for each pursuer, then engages.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
import socket
import subprocess
import sys
from collections.abc import AsyncIterator
from pathlib import Path
from typing import Any

import pytest
import torch
from conftest import LOCKSTEP
from pymavlink.dialects.v20 import ardupilotmega as mavlink2
from sitl_helpers import SIM_SETPOINT_PERIOD_S, Gcs, lockstep_fleet

from policy.registry import resolve_policy
from sitl_mock.mavlink import MockSitl
from sitl_mock.mavlink.dialect import mavlink
from swarmcore.faults import FaultConfig
from swarmcore.scenario import Scenario, load_scenario
from swarmctl.embedded import fly_embedded
from swarmctl.engagement import EngagementConfig

SPEEDUP = 5.0  # the mock-only tests (a real-time pymavlink GCS); engagements: lockstep
CUSTOM = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
ARM = mavlink.MAV_CMD_COMPONENT_ARM_DISARM
TAKEOFF = mavlink.MAV_CMD_NAV_TAKEOFF
PX4_OFFBOARD = 6 << 16
PX4_LOITER = (4 << 16) | (3 << 24)
PX4_TAKEOFF = (4 << 16) | (2 << 24)
ARDU_GUIDED = 4


def _scenario() -> Scenario:
    """3v1-fan deployed lower (a short climb) with a wide capture radius: short flights."""
    sc = load_scenario("3v1-fan")
    dep = sc.deployment.model_copy(
        update={"pursuer_alt_m": 60.0, "evader_alt_m": 60.0, "alt_jitter_m": 5.0}
    )
    return sc.model_copy(
        update={"deployment": dep, "capture": sc.capture.model_copy(update={"radius_m": 150.0})}
    )


def _config(**kw: Any) -> EngagementConfig:
    return EngagementConfig(discover_timeout_s=3.0, position_timeout_s=3.0, **kw)


@contextlib.asynccontextmanager
async def _grounded(autopilot: str) -> AsyncIterator[tuple[MockSitl, Gcs]]:
    # A paced lockstep clock: the GCS's setpoint stream is timed on it, so a loaded host
    # slows simulated time down instead of starving the stream.
    async with lockstep_fleet(
        _scenario(),
        seed=4,
        max_speedup=SPEEDUP,
        autopilot=autopilot,
        grounded=True,
        streams="always",  # this GCS reads the streams without asking
    ) as pair:
        yield pair


async def _landed_state(gcs: Gcs, sysid: int) -> int:
    msg = await gcs.recv_until(
        lambda m: m.get_type() == "EXTENDED_SYS_STATE" and m.get_srcSystem() == sysid
    )
    return int(msg.landed_state)  # type: ignore[attr-defined]


# ---------------------------------------------------------------------------- the mock
@pytest.mark.parametrize(
    ("autopilot", "refused"),
    [("px4", mavlink.MAV_RESULT_DENIED), ("ardupilot", mavlink.MAV_RESULT_FAILED)],
)
async def test_grounded_start_refuses_takeoff_until_armed(autopilot: str, refused: int) -> None:
    async with _grounded(autopilot) as (sitl, gcs):
        floor = sitl.scenario.arena.alt_min_m
        p = sitl.truth().p_pos[0]
        assert deployment_xy_matches(sitl) and torch.all(p[:, 2] == floor)
        assert not any(v.armed for v in sitl.pursuers)
        hb = await gcs.wait_heartbeat(2)
        assert not hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED  # type: ignore[attr-defined]
        assert await _landed_state(gcs, 2) == mavlink.MAV_LANDED_STATE_ON_GROUND
        alt = sitl.scenario.origin.alt_m + 50.0 if autopilot == "px4" else 50.0
        # Disarmed: the autopilot refuses the take-off, and nothing moves.
        assert await gcs.command(2, TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan, alt) == refused
        if autopilot == "ardupilot":
            # Armed but not in GUIDED: Copter refuses too. Landed, modes change disarmed.
            assert await gcs.command(2, ARM, 1.0) == 0
            assert await gcs.command(2, TAKEOFF, 0, 0, 0, 0, 0, 0, alt) == refused
            assert await gcs.command(2, ARM, 0.0) == 0  # on the ground: disarms unforced
            assert await gcs.command(2, mavlink.MAV_CMD_DO_SET_MODE, CUSTOM, ARDU_GUIDED) == 0
            assert sitl.vehicle(2).mode.name == "GUIDED"
        assert sitl.vehicle(2).counters.takeoffs_refused >= 1
        await asyncio.sleep(0.5)
        assert float(sitl.truth().p_pos[0, 1, 2]) == floor
        assert sitl.world.step_count.item() == 0


async def test_px4_takeoff_then_position_setpoints_while_the_evaders_wait() -> None:
    async with _grounded("px4") as (sitl, gcs):
        e0 = sitl.truth().e_pos[0].clone()
        start = sitl.truth().p_pos[0, 0].tolist()
        # A faster climb than PX4's default 1.5 m/s keeps the test short.
        gcs.mav.param_set_send(1, 1, b"MPC_TKO_SPEED", 5.0, mavlink.MAV_PARAM_TYPE_REAL32)
        await gcs.recv_until(lambda m: m.get_type() == "PARAM_VALUE")
        assert await gcs.command(1, ARM, 1.0) == 0
        assert sitl.vehicle(1).mode.name == "AUTO.LOITER"  # arms in its mode, on the ground
        climb_to = start[2] + 30.0
        amsl = sitl.scenario.origin.alt_m + climb_to  # PX4's param7 is AMSL
        assert await gcs.command(1, TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan, amsl) == 0
        hb = await gcs.recv_until(
            lambda m: (
                m.get_type() == "HEARTBEAT"
                and m.get_srcSystem() == 1
                and m.custom_mode == PX4_TAKEOFF
            )
        )
        assert hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED  # type: ignore[attr-defined]
        # AUTO.TAKEOFF ends in AUTO.LOITER at the altitude.
        await gcs.recv_until(
            lambda m: (
                m.get_type() == "HEARTBEAT"
                and m.get_srcSystem() == 1
                and m.custom_mode == PX4_LOITER
            ),
            timeout_s=120.0,
        )
        z = float(sitl.truth().p_pos[0, 0, 2])
        assert abs(z - climb_to) < 1.5, z
        assert await _landed_state(gcs, 1) == mavlink.MAV_LANDED_STATE_IN_AIR
        # Position setpoints (LOCAL_NED: x north, y east, z down) in OFFBOARD: 40 m east.
        goal = (start[0] + 40.0, start[1], climb_to)
        mask = 0b0000_1101_1111_1000  # position only

        async def stream() -> None:
            while True:
                gcs.mav.set_position_target_local_ned_send(
                    0, 1, 1, mavlink.MAV_FRAME_LOCAL_NED, mask,
                    goal[1], goal[0], -goal[2], 0, 0, 0, 0, 0, 0, 0, 0,
                )  # fmt: skip
                await sitl.clock.sleep(SIM_SETPOINT_PERIOD_S)

        task = asyncio.create_task(stream())
        try:
            await asyncio.sleep(0.1)
            assert await gcs.command_retrying(1, mavlink.MAV_CMD_DO_SET_MODE, CUSTOM, 6, 0) == 0
            t0 = sitl.sim_time_s
            async with asyncio.timeout(120):  # 40 m within 30 simulated seconds
                while sitl.sim_time_s < t0 + 30.0:
                    p = sitl.truth().p_pos[0, 0].tolist()
                    if math.dist(p, goal) < 2.0:
                        break
                    await asyncio.sleep(0.05)
            assert math.dist(sitl.truth().p_pos[0, 0].tolist(), goal) < 2.0
            assert sitl.vehicle(1).mode.name == "OFFBOARD"
        finally:
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await task
        # No head start: the world (evaders, episode time) waited all along.
        assert sitl.world.step_count.item() == 0
        assert float((sitl.truth().e_pos[0] - e0).norm()) == 0.0
        # The others never left the ground.
        assert torch.all(sitl.truth().p_pos[0, 1:, 2] == sitl.scenario.arena.alt_min_m)


def deployment_xy_matches(sitl: MockSitl) -> bool:
    assert sitl.deployment_enu_m is not None
    p = sitl.truth().p_pos[0]
    return bool(torch.allclose(p[:, :2], sitl.deployment_enu_m[:, :2]))


# ---------------------------------------------------------------------------- the bridge
def _climb_fast(sitl: MockSitl) -> None:
    """Every pursuer climbs at 5 m/s (as a user may set it): a short take-off."""
    for v in sitl.pursuers:
        v.params.set(v.profile.climb_speed_param, 5.0 / v.profile.climb_speed_scale)


async def _fly_takeoff(sc: Scenario, autopilot: str, start: Any) -> Any:
    """The embedded engagement from the ground with ``--takeoff`` (rule-based, seed 3)."""
    return await fly_embedded(
        sc,
        resolve_policy("heuristic", sc),
        seed=3,
        speedup=LOCKSTEP,
        autopilot=autopilot,  # type: ignore[arg-type]
        config=_config(takeoff=True, deployment_seed=3),
        grounded=True,
        on_start=start,
    )


async def test_px4_arming_temporarily_rejected_is_retried() -> None:
    # PX4 answers an arming request TEMPORARILY_REJECTED while a pre-flight check still
    # fails after boot (stock SITL, 1-2 s after its estimator had a position): "retrying
    # later should work", so the bridge retries until it arms, and the take-off goes on.
    sc = _scenario()
    seen: dict[str, Any] = {}

    def start(bridge: Any, sitl: MockSitl) -> None:
        seen["sitl"] = sitl
        sitl.vehicle(1).prearm_s = 4.0
        _climb_fast(sitl)

    result = await _fly_takeoff(sc, "px4", start)
    v1 = seen["sitl"].vehicle(1)
    assert v1.counters.arms_refused >= 2, v1.counters
    assert any(e.kind == "armed" and e.sysid == 1 for e in result.events), result.reason
    assert "refused" not in result.reason, result.reason


@pytest.mark.parametrize(("autopilot", "hold"), [("px4", "AUTO.LOITER"), ("ardupilot", "LOITER")])
async def test_takeoff_flies_to_the_deployment_then_engages(autopilot: str, hold: str) -> None:
    sc = _scenario()
    seen: dict[str, Any] = {}

    def start(bridge: Any, sitl: MockSitl) -> None:
        seen["sitl"] = sitl
        seen["start_z"] = sitl.truth().p_pos[0, :, 2].tolist()
        seen["armed"] = [v.armed for v in sitl.pursuers]
        # Pursuer 1 was parked 30 m east of its spot: it must fly there, not only climb.
        with torch.inference_mode():  # the mock's world lives in inference mode
            sitl.world.p_pos[0, 0, 0] += 30.0
        _climb_fast(sitl)

    result = await _fly_takeoff(sc, autopilot, start)
    sitl = seen["sitl"]
    assert seen["start_z"] == [sc.arena.alt_min_m] * 3 and seen["armed"] == [False] * 3
    # Judged to an end (which one depends on the policy and timing, not on the take-off).
    assert result.outcome in ("captured", "escaped", "timeout"), (
        result.reason,
        [e.as_dict() for e in result.events],
    )
    if result.outcome == "captured":
        assert sitl.outcome.name == "CAPTURED"  # the mock judged the same on its truth
    kinds = [e.kind for e in result.events]
    for sysid in (1, 2, 3):
        mine = [e.kind for e in result.events if e.sysid == sysid]
        assert mine.index("armed") < mine.index("takeoff") < mine.index("climbed")
        assert mine.index("climbed") < mine.index("deploying") < mine.index("deployed")
    assert kinds.index("deployed") < kinds.index("engaged")
    if result.outcome != "timeout":
        assert kinds.index("engaged") < kinds.index(result.outcome)
    # The engagement started from the scenario's deployment (the mock's draw for the seed).
    first = torch.from_numpy(result.trajectory[0][1])
    dep = sitl.deployment_enu_m.double()
    assert float((first - dep).norm(dim=-1).max()) < 10.0, (first, dep)
    assert sitl.vehicle(1).counters.position_setpoints > 0
    # No head start: the world's clock ran for the engagement only, not the take-off
    # (several seconds of climbing); a little slack for the switch into OFFBOARD.
    assert float(sitl.world.t_s[0]) <= result.duration_s + 3.0, (sitl.world.t_s, result.duration_s)
    assert sorted(result.held) == [1, 2, 3]
    assert all(v.mode.name == hold and v.armed for v in sitl.pursuers)


@pytest.mark.parametrize(("autopilot", "mode"), [("px4", "AUTO.LOITER"), ("ardupilot", "LOITER")])
async def test_without_takeoff_grounded_pursuers_time_out_by_name(
    autopilot: str, mode: str
) -> None:
    sc = _scenario()
    seen: dict[str, Any] = {}
    result = await fly_embedded(
        sc,
        resolve_policy("heuristic", sc),
        speedup=LOCKSTEP,
        autopilot=autopilot,  # type: ignore[arg-type]
        config=_config(airborne_timeout_s=2.0),
        grounded=True,
        on_start=lambda bridge, sitl: seen.update(sitl=sitl),
    )
    assert result.outcome == "aborted"
    assert "[1, 2, 3]" in result.reason and "on the ground" in result.reason, result.reason
    assert "--takeoff" in result.reason
    waiting = [e for e in result.events if e.kind == "waiting"]
    assert waiting and "[1, 2, 3]" in waiting[0].text
    sitl = seen["sitl"]  # never armed, never commanded
    assert not any(v.armed for v in sitl.pursuers) and result.held == []
    assert all(v.mode.name == mode for v in sitl.pursuers)
    assert all(v.counters.takeoffs == 0 for v in sitl.pursuers)


@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
async def test_refused_takeoff_ends_safely_with_the_reason(autopilot: str) -> None:
    sc = _scenario()
    seen: dict[str, Any] = {}
    result = await fly_embedded(
        sc,
        resolve_policy("heuristic", sc),
        speedup=LOCKSTEP,
        autopilot=autopilot,  # type: ignore[arg-type]
        config=_config(takeoff=True),
        grounded=True,
        faults=FaultConfig(refuse_modes=(2,)),
        on_start=lambda bridge, sitl: seen.update(sitl=sitl),
    )
    assert result.outcome == "aborted"
    assert "pursuer 2" in result.reason and "take-off refused" in result.reason, result.reason
    sitl = seen["sitl"]
    assert sitl.vehicle(2).counters.fault_refusals >= 1
    for v in sitl.pursuers:
        # Safe: nothing is left armed on the ground; what flies, holds.
        if v.on_ground():
            assert not v.armed, (v.system_id, v.mode.name)
        else:
            assert v.armed and v.mode.kind.value == "hold", (v.system_id, v.mode.name)
    assert not sitl.vehicle(2).armed
    assert sitl.world.step_count.item() == 0  # the engagement never started


async def test_takeoff_of_real_vehicles_needs_live() -> None:
    sc = _scenario()
    seen: dict[str, Any] = {}
    result = await fly_embedded(
        sc,
        resolve_policy("heuristic", sc),
        speedup=LOCKSTEP,
        config=_config(takeoff=True, allow_arm=False),
        grounded=True,
        on_start=lambda bridge, sitl: seen.update(sitl=sitl),
    )
    assert result.outcome == "aborted" and "--live" in result.reason, result.reason
    assert not any(v.armed for v in seen["sitl"].pursuers)
    for v in seen["sitl"].pursuers:
        # No command but the stream requests (one per stream asked, one for home).
        st = result.streams[str(v.system_id)]
        asked = 1 + sum(s["requests"] for k, s in st.items() if k != "home_position")
        assert v.counters.commands == asked and v.counters.takeoffs == 0


def test_takeoff_settings_are_checked() -> None:
    with pytest.raises(ValueError, match="deploy_tolerance_m"):
        EngagementConfig(deploy_tolerance_m=0.0)
    with pytest.raises(ValueError, match="takeoff_timeout_s"):
        EngagementConfig(takeoff_timeout_s=math.nan)


# ---------------------------------------------------------------------------- the command
ROOT = Path(__file__).resolve().parents[1]


def _swarmctl(*args: str, timeout_s: float = 120.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "swarmctl.cli", *args],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=timeout_s,
        check=False,
    )


def test_engage_takeoff_flies_the_embedded_mock_from_the_ground(tmp_path: Path) -> None:
    sc = _scenario()
    low = sc.deployment.model_copy(update={"pursuer_alt_m": 30.0})  # a 10 m climb
    text = sc.model_copy(update={"deployment": low}).to_toml()
    text = text.replace('name = "3v1-fan"', 'name = "low-fan"')
    path = tmp_path / "low-fan.toml"
    path.write_text(text, encoding="utf-8")
    proc = _swarmctl(
        "engage", "--scenario", str(path), "--takeoff", "--speedup", "max", "--seed", "3",
        "--policy", "heuristic", "--json",
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    result = json.loads(proc.stdout)
    assert result["outcome"] in ("captured", "escaped", "timeout"), result["reason"]
    kinds = [e["kind"] for e in result["events"]]
    assert kinds.count("armed") == 3 and kinds.count("deployed") == 3
    assert kinds.index("deployed") < kinds.index("engaged")
    assert "seed 3" in next(e["text"] for e in result["events"] if e["kind"] == "takeoff")


def test_engage_grounded_is_for_the_embedded_mock_only() -> None:
    from typer.testing import CliRunner

    from swarmctl.cli import app

    # in this process (the command's own app): refusals need no interpreter start
    r = CliRunner().invoke(app, ["engage", "--connect", "udpin:127.0.0.1:0", "--grounded"])
    out = " ".join(r.output.split())
    assert r.exit_code == 2 and "--grounded" in out and "real" in out, out
    r = CliRunner().invoke(app, ["engage", "--takeoff", "--deploy-tolerance", "0"])
    assert r.exit_code == 2
    assert "--deploy-tolerance: Input should be greater than 0" in " ".join(r.output.split())


async def test_takeoff_timeout_names_the_laggards_and_holds_what_flies() -> None:
    sc = _scenario()
    seen: dict[str, Any] = {}
    result = await fly_embedded(
        sc,
        resolve_policy("heuristic", sc),
        speedup=LOCKSTEP,
        config=_config(takeoff=True, takeoff_timeout_s=6.0),  # a 40 m climb takes ~27 s
        grounded=True,
        on_start=lambda bridge, sitl: seen.update(sitl=sitl),
    )
    assert result.outcome == "aborted"
    assert "pursuer(s) [1, 2, 3] not within 5 m of their deployment" in result.reason, result.reason
    assert "after 6 s" in result.reason
    sitl = seen["sitl"]
    assert sorted(result.held) == [1, 2, 3]  # off the ground: held where they are
    assert all(v.armed and v.mode.name == "AUTO.LOITER" for v in sitl.pursuers)
    assert sitl.world.step_count.item() == 0


async def test_a_pilot_taking_a_pursuer_on_its_way_up_ends_the_takeoff() -> None:
    sc = _scenario()
    seen: dict[str, Any] = {}
    pilot = mavlink2.MAVLink(None, srcSystem=250, srcComponent=190)  # a second GCS
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)

    def on_event(ev: Any) -> None:
        if ev.kind == "deploying" and ev.sysid == 2:  # the pilot switches it to LOITER
            msg = pilot.command_long_encode(
                2, 1, mavlink.MAV_CMD_DO_SET_MODE, 0, CUSTOM, 4, 3, 0, 0, 0, 0
            )
            sock.sendto(bytes(msg.pack(pilot)), ("127.0.0.1", seen["sitl"].gcs_local_port))

    def start(bridge: Any, sitl: MockSitl) -> None:
        seen["sitl"] = sitl
        with torch.inference_mode():  # the mock's world lives in inference mode
            sitl.world.p_pos[0, 1, 1] += 60.0  # parked 60 m north: seconds of flight to its spot
        for v in sitl.pursuers:
            v.params.set("MPC_TKO_SPEED", 5.0)

    try:
        result = await fly_embedded(
            sc,
            resolve_policy("heuristic", sc),
            speedup=LOCKSTEP,
            config=_config(takeoff=True),
            grounded=True,
            on_start=start,
            on_event=on_event,
        )
    finally:
        sock.close()
    assert result.outcome == "aborted"
    assert "pursuer(s) [2] left OFFBOARD/GUIDED" in result.reason, result.reason
    assert "AUTO.LOITER" in result.reason
    assert seen["sitl"].world.step_count.item() == 0
