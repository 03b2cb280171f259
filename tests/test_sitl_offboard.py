"""OFFBOARD attitude control of a mock PX4 pursuer over raw pymavlink, frames end to end.

The setpoint quaternions are built in this file from NED Euler angles (not with
``swarmcore.frames``), so a wrong frame convention in the mock makes the vehicle fly
the wrong way and these tests fail.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
from collections.abc import AsyncIterator

import pytest
from sitl_helpers import (
    PX4_LOITER,
    PX4_OFFBOARD,
    SIM_SETPOINT_PERIOD_S,
    Gcs,
    lockstep_fleet,
    q_from_euler_ned,
    sim_sleep,
    stream_attitude,
)

from sitl_mock.mavlink import MockSitl
from sitl_mock.mavlink.dialect import mavlink

CUSTOM = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED


@pytest.fixture
async def fleet() -> AsyncIterator[tuple[MockSitl, Gcs]]:
    """On a paced lockstep clock, the setpoints streamed in simulated time: a loaded
    host cannot starve the stream into PX4's offboard-loss failsafe."""
    async with lockstep_fleet("3v1-fan", seed=1) as pair:
        yield pair


@contextlib.asynccontextmanager
async def streaming(
    sitl: MockSitl, gcs: Gcs, sysid: int, q: list[float], thrust: float
) -> AsyncIterator[None]:
    task = asyncio.create_task(
        stream_attitude(gcs, sysid, q, thrust, SIM_SETPOINT_PERIOD_S, clock=sitl.clock)
    )
    try:
        yield
    finally:
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task


@pytest.mark.parametrize(
    ("roll_deg", "pitch_deg", "yaw_deg", "expected_enu"),
    [
        (0.0, -15.0, 0.0, (0.0, 1.0)),  # nose down, heading north: fly north (+y ENU)
        (0.0, -15.0, 90.0, (1.0, 0.0)),  # heading east: fly east (+x ENU)
        (15.0, 0.0, 0.0, (1.0, 0.0)),  # right wing down, heading north: slide east
        (0.0, 15.0, 0.0, (0.0, -1.0)),  # nose up, heading north: fly south
    ],
)
async def test_attitude_in_ned_moves_the_vehicle_in_enu(
    fleet: tuple[MockSitl, Gcs],
    roll_deg: float,
    pitch_deg: float,
    yaw_deg: float,
    expected_enu: tuple[float, float],
) -> None:
    sitl, gcs = fleet
    q = q_from_euler_ned(math.radians(roll_deg), math.radians(pitch_deg), math.radians(yaw_deg))
    tilt = math.radians(max(abs(roll_deg), abs(pitch_deg)))
    thrust = sitl.scenario.pursuer.hover_thrust / math.cos(tilt)  # level flight
    async with streaming(sitl, gcs, 1, q, thrust):
        await asyncio.sleep(0.05)
        assert await gcs.command_retrying(1, mavlink.MAV_CMD_DO_SET_MODE, CUSTOM, 6, 0) == 0
        hb = await gcs.wait_heartbeat(1)
        assert hb.custom_mode == PX4_OFFBOARD
        start = sitl.truth().p_pos[0, 0].tolist()
        await sim_sleep(sitl, 4.0)
        end = sitl.truth().p_pos[0, 0].tolist()
        vel = await gcs.recv_until(
            lambda m: m.get_type() == "GLOBAL_POSITION_INT" and m.get_srcSystem() == 1
        )
    dx, dy, dz = (end[0] - start[0], end[1] - start[1], end[2] - start[2])
    horiz = math.hypot(dx, dy)
    assert horiz > 5.0
    along = (dx * expected_enu[0] + dy * expected_enu[1]) / horiz
    assert along > 0.95  # within ~18 degrees of the expected ENU direction
    assert abs(dz) < 0.5 * horiz  # roughly level
    # And the telemetry reports it back in NED: vx north, vy east.
    v_ned = (vel.vx, vel.vy)
    assert (v_ned[0] * expected_enu[1] + v_ned[1] * expected_enu[0]) > 0
    assert sitl.vehicle(1).mode.name == "OFFBOARD"


async def test_setpoints_outside_offboard_do_not_steer(fleet: tuple[MockSitl, Gcs]) -> None:
    sitl, gcs = fleet
    q = q_from_euler_ned(0.0, math.radians(-30.0), 0.0)
    start = sitl.truth().p_pos[0, 0].clone()
    async with streaming(sitl, gcs, 1, q, 0.8):
        await sim_sleep(sitl, 3.0)
    assert float((sitl.truth().p_pos[0, 0] - start).norm()) < 3.0  # still holding


async def test_offboard_loss_fails_safe_into_hold(fleet: tuple[MockSitl, Gcs]) -> None:
    sitl, gcs = fleet
    q = q_from_euler_ned(0.0, math.radians(-20.0), math.radians(90.0))
    async with streaming(sitl, gcs, 2, q, 0.55):
        await asyncio.sleep(0.05)
        assert await gcs.command_retrying(2, mavlink.MAV_CMD_DO_SET_MODE, CUSTOM, 6, 0) == 0
        await sim_sleep(sitl, 3.0)
    lost_at = sitl.sim_time_s
    assert sitl.vehicle(2).mode.name == "OFFBOARD"
    hb = await gcs.recv_until(
        lambda m: (
            m.get_type() == "HEARTBEAT" and m.get_srcSystem() == 2 and m.custom_mode == PX4_LOITER
        ),
        timeout_s=5.0,
    )
    assert hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED
    # COM_OF_LOSS_T is 1 s of simulated time; the heartbeat shows hold soon after.
    assert sitl.sim_time_s - lost_at < 3.0
    assert sitl.vehicle(2).counters.failsafes == 1
    hold = sitl.vehicle(2).target_enu_m
    await sim_sleep(sitl, 12.0)  # braking from ~15 m/s, then back to the point
    speed = float(sitl.truth().p_vel[0, 1].norm())
    off = math.dist(sitl.truth().p_pos[0, 1].tolist(), hold)
    assert speed < 3.0 and off < 15.0, (speed, off)
    # Other vehicles were never touched.
    assert sitl.vehicle(1).mode.name == "AUTO.LOITER"


async def test_forced_disarm_drops_the_vehicle_and_rearm_holds(fleet: tuple[MockSitl, Gcs]) -> None:
    sitl, gcs = fleet
    arm = mavlink.MAV_CMD_COMPONENT_ARM_DISARM
    z0 = float(sitl.truth().p_pos[0, 2, 2])
    assert await gcs.command(3, arm, 0.0, 21196) == 0
    hb = await gcs.wait_heartbeat(3)
    assert not hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED
    await sim_sleep(sitl, 2.0)
    assert float(sitl.truth().p_pos[0, 2, 2]) < z0 - 5.0  # falling
    # A disarmed vehicle refuses OFFBOARD and other mode changes.
    assert await gcs.command(3, mavlink.MAV_CMD_DO_SET_MODE, CUSTOM, 4, 3) != 0
    assert await gcs.command(3, arm, 1.0) == 0
    assert sitl.vehicle(3).mode.name == "AUTO.LOITER"
