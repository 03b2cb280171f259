"""``autopilot="ardupilot"``: the mock pursuers as ArduPilot Copter presents itself."""

from __future__ import annotations

import asyncio
import contextlib
import math
from collections.abc import AsyncIterator

import pytest
from sitl_helpers import Gcs, q_from_euler_ned, sim_sleep, stream_attitude

from sitl_mock.mavlink import MockSitl
from sitl_mock.mavlink.dialect import mavlink

# A stock ArduPilot streams only on request; these tests read the streams directly.
pytestmark = pytest.mark.fleet(scenario="3v1-fan", seed=5, autopilot="ardupilot", streams="always")
CUSTOM = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
GUIDED_NOGPS, LOITER, STABILIZE = 20, 5, 0


@contextlib.asynccontextmanager
async def streaming(gcs: Gcs, sysid: int, q: list[float], thrust: float) -> AsyncIterator[None]:
    task = asyncio.create_task(stream_attitude(gcs, sysid, q, thrust))
    try:
        yield
    finally:
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task


async def test_heartbeat_modes_and_params_are_ardupilots(fleet: tuple[MockSitl, Gcs]) -> None:
    sitl, gcs = fleet
    hb = await gcs.wait_heartbeat(2)
    assert hb.autopilot == mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA
    assert hb.custom_mode == LOITER
    assert hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED
    set_mode = mavlink.MAV_CMD_DO_SET_MODE
    assert await gcs.command(2, set_mode, CUSTOM, STABILIZE) == mavlink.MAV_RESULT_FAILED
    assert await gcs.command(2, set_mode, CUSTOM, 99) == mavlink.MAV_RESULT_FAILED
    assert await gcs.command(2, set_mode, CUSTOM, float("nan")) == mavlink.MAV_RESULT_DENIED
    assert await gcs.command(2, set_mode, CUSTOM, 17) == mavlink.MAV_RESULT_ACCEPTED  # BRAKE
    assert (await gcs.wait_heartbeat(2)).custom_mode == 17
    # Disarming in flight without force: ArduPilot answers FAILED.
    assert (
        await gcs.command(2, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0) == mavlink.MAV_RESULT_FAILED
    )
    gcs.mav.param_request_read_send(2, 1, b"MOT_THST_HOVER", -1)
    m = await gcs.recv_until(
        lambda m: m.get_type() == "PARAM_VALUE" and m.param_id == "MOT_THST_HOVER"
    )
    assert m.param_value == pytest.approx(sitl.scenario.pursuer.hover_thrust)
    gcs.mav.param_request_read_send(2, 1, b"GUID_TIMEOUT", -1)
    m = await gcs.recv_until(
        lambda m: m.get_type() == "PARAM_VALUE" and m.param_id == "GUID_TIMEOUT"
    )
    assert m.param_value == pytest.approx(3.0)


async def test_guided_nogps_holds_until_the_first_setpoint(fleet: tuple[MockSitl, Gcs]) -> None:
    sitl, gcs = fleet
    # Unlike PX4, ArduPilot enters GUIDED_NOGPS without a setpoint stream.
    assert await gcs.command(1, mavlink.MAV_CMD_DO_SET_MODE, CUSTOM, GUIDED_NOGPS) == 0
    start = sitl.truth().p_pos[0, 0].clone()
    await sim_sleep(sitl, 3.0)
    assert float((sitl.truth().p_pos[0, 0] - start).norm()) < 3.0
    assert sitl.vehicle(1).mode.name == "GUIDED_NOGPS"


@pytest.mark.parametrize(("thrust", "climb_sign"), [(0.5, 0), (1.0, 1), (0.0, -1)])
async def test_thrust_is_a_climb_rate_by_default(
    fleet: tuple[MockSitl, Gcs], thrust: float, climb_sign: int
) -> None:
    sitl, gcs = fleet
    level = q_from_euler_ned(0.0, 0.0, 0.0)
    async with streaming(gcs, 1, level, thrust):
        await asyncio.sleep(0.05)
        assert await gcs.command(1, mavlink.MAV_CMD_DO_SET_MODE, CUSTOM, GUIDED_NOGPS) == 0
        await sim_sleep(sitl, 2.0)  # settle on the climb rate
        vz = float(sitl.truth().p_vel[0, 0, 2])
    expected = {0: 0.0, 1: 2.5, -1: -1.5}[climb_sign]  # WPNAV_SPEED_UP / _DN, m/s
    assert vz == pytest.approx(expected, abs=0.6)


async def test_guid_options_bit_3_reads_thrust_as_thrust(fleet: tuple[MockSitl, Gcs]) -> None:
    sitl, gcs = fleet
    gcs.mav.param_set_send(1, 1, b"GUID_OPTIONS", 8.0, mavlink.MAV_PARAM_TYPE_INT32)
    m = await gcs.recv_until(
        lambda m: m.get_type() == "PARAM_VALUE" and m.param_id == "GUID_OPTIONS"
    )
    assert m.param_value == 8.0  # ArduPilot sends integers as plain floats
    tilt = math.radians(20.0)
    q = q_from_euler_ned(0.0, -tilt, math.radians(180.0))  # nose down, heading south
    thrust = sitl.vehicle(1).hover_thrust / math.cos(tilt)
    async with streaming(gcs, 1, q, thrust):
        await asyncio.sleep(0.05)
        assert await gcs.command(1, mavlink.MAV_CMD_DO_SET_MODE, CUSTOM, GUIDED_NOGPS) == 0
        start = sitl.truth().p_pos[0, 0].tolist()
        await sim_sleep(sitl, 4.0)
        end = sitl.truth().p_pos[0, 0].tolist()
    assert end[1] - start[1] < -10.0  # south is -y in ENU
    assert abs(end[0] - start[0]) < 0.3 * abs(end[1] - start[1])


@pytest.mark.parametrize("boost", [1, 0])
async def test_angle_boost_divides_the_thrust_by_the_tilts_cosine(
    fleet: tuple[MockSitl, Gcs], boost: int
) -> None:
    """ATC_ANGLE_BOOST on (the default): hover thrust at a 30 degree tilt holds altitude,
    as GUIDED's get_throttle_boosted makes it; off: the same thrust sinks."""
    sitl, gcs = fleet
    for name, value, ptype in (
        (b"GUID_OPTIONS", 8.0, mavlink.MAV_PARAM_TYPE_INT32),
        (b"ATC_ANGLE_BOOST", float(boost), mavlink.MAV_PARAM_TYPE_INT8),
    ):
        gcs.mav.param_set_send(1, 1, name, value, ptype)
        m = await gcs.recv_until(
            lambda m, n=name.decode(): m.get_type() == "PARAM_VALUE" and m.param_id == n
        )
        assert m.param_value == value
    q = q_from_euler_ned(0.0, -math.radians(30.0), 0.0)
    async with streaming(gcs, 1, q, sitl.vehicle(1).hover_thrust):
        await asyncio.sleep(0.05)
        assert await gcs.command(1, mavlink.MAV_CMD_DO_SET_MODE, CUSTOM, GUIDED_NOGPS) == 0
        start_up = float(sitl.truth().p_pos[0, 0, 2])
        await sim_sleep(sitl, 3.0)
        climb_m = float(sitl.truth().p_pos[0, 0, 2]) - start_up
    if boost:
        assert abs(climb_m) < 2.0
    else:  # a vertical acceleration of g (cos 30 - 1) = -1.3 m/s^2: about 6 m in 3 s
        assert climb_m < -3.0


async def test_guid_timeout_levels_off_and_stays_guided(fleet: tuple[MockSitl, Gcs]) -> None:
    sitl, gcs = fleet
    gcs.mav.param_set_send(1, 1, b"GUID_OPTIONS", 8.0, mavlink.MAV_PARAM_TYPE_INT32)
    q = q_from_euler_ned(math.radians(20.0), 0.0, 0.0)  # roll right: slide east
    async with streaming(gcs, 1, q, 0.55):
        await asyncio.sleep(0.05)
        assert await gcs.command(1, mavlink.MAV_CMD_DO_SET_MODE, CUSTOM, GUIDED_NOGPS) == 0
        await sim_sleep(sitl, 3.0)
    assert float(sitl.truth().p_vel[0, 0].norm()) > 3.0
    await sim_sleep(sitl, 10.0)  # GUID_TIMEOUT (3 s), then braking to rest
    assert sitl.vehicle(1).mode.name == "GUIDED_NOGPS"
    assert sitl.vehicle(1).counters.failsafes == 1
    assert float(sitl.truth().p_vel[0, 0].norm()) < 1.5
