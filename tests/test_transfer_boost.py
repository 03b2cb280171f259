"""The mock ArduPilot's angle boost (ATC_ANGLE_BOOST) follows the vehicle's current lean.

ArduPilot's ``AC_AttitudeControl_Multi::get_throttle_boosted`` divides the throttle by
``cosf(_thrust_angle_rad)``, the angle of the body's thrust axis from vertical that
``AC_AttitudeControl::thrust_vector_rotation_angles`` computes from the body attitude
("the current lean angle"), and multiplies it by ``clamp(10 cos_pitch cos_roll, 0, 1)``,
also the current attitude's. It is not the setpoint's tilt: during a tilt step the
vehicle is boosted for the lean it has reached, not the one it was asked for.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import math
from collections.abc import AsyncIterator

import pytest
from sitl_helpers import Gcs, q_from_euler_ned, sim_sleep, stream_attitude

from sitl_mock.mavlink import MockSitl
from sitl_mock.mavlink.dialect import mavlink
from sitl_mock.mavlink.pursuer import PursuerVehicle, angle_boost

pytestmark = pytest.mark.fleet(scenario="3v1-fan", seed=5, autopilot="ardupilot", streams="always")
GUIDED_NOGPS = 20


def _pitched(deg: float) -> tuple[float, float, float, float]:
    w, x, y, z = q_from_euler_ned(0.0, -math.radians(deg), 0.0)
    return (w, x, y, z)


@pytest.mark.parametrize(
    ("lean_deg", "factor"),
    [
        (0.0, 1.0),
        (30.0, 1.0 / math.cos(math.radians(30.0))),
        (60.0, 2.0),
        # Beyond 84.3 degrees the cosine's floor (0.1) and the inverted factor act.
        (87.0, 10.0 * math.cos(math.radians(87.0)) / 0.1),
        (95.0, 0.0),  # inverted: no thrust
    ],
)
def test_angle_boost_factor_of_the_lean(lean_deg: float, factor: float) -> None:
    assert angle_boost(_pitched(lean_deg)) == pytest.approx(factor, rel=1e-9, abs=1e-12)


@contextlib.asynccontextmanager
async def streaming(gcs: Gcs, q: list[float], thrust: float) -> AsyncIterator[None]:
    task = asyncio.create_task(stream_attitude(gcs, 1, q, thrust))
    try:
        yield
    finally:
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task


async def _set_param(gcs: Gcs, name: bytes, value: float, ptype: int) -> None:
    gcs.mav.param_set_send(1, 1, name, value, ptype)
    m = await gcs.recv_until(
        lambda m: m.get_type() == "PARAM_VALUE" and m.param_id == name.decode()
    )
    assert m.param_value == value


async def test_guided_boost_is_the_current_leans_not_the_setpoints(
    fleet: tuple[MockSitl, Gcs],
) -> None:
    """A 30 degree setpoint at hover thrust: the load factor is 1 while the vehicle is
    still level, 1 / cos(lean) for the lean it has (40 degrees: 1 / cos 40, not
    1 / cos 30), and 1 with ATC_ANGLE_BOOST off."""
    sitl, gcs = fleet
    await _set_param(gcs, b"GUID_OPTIONS", 8.0, mavlink.MAV_PARAM_TYPE_INT32)
    vehicle = sitl.vehicle(1)
    assert isinstance(vehicle, PursuerVehicle)
    hover = vehicle.hover_thrust
    async with streaming(gcs, q_from_euler_ned(0.0, -math.radians(30.0), 0.0), hover):
        await asyncio.sleep(0.05)
        assert await gcs.command(1, mavlink.MAV_CMD_DO_SET_MODE, 1, GUIDED_NOGPS) == 0
        await sim_sleep(sitl, 0.3)

        def load_factor_at(lean_deg: float) -> float:
            # Synchronous: no world step can come between the state set and the demand.
            real = vehicle.snapshot
            assert real is not None
            vehicle.snapshot = dataclasses.replace(real, q_ned=_pitched(lean_deg))
            try:
                demand = vehicle.demand(sitl.clock.now())
            finally:
                vehicle.snapshot = real
            assert demand.kind == "attitude"
            return demand.load_factor

        assert load_factor_at(0.0) == pytest.approx(1.0, rel=1e-6)
        assert load_factor_at(30.0) == pytest.approx(1.0 / math.cos(math.radians(30.0)))
        assert load_factor_at(40.0) == pytest.approx(1.0 / math.cos(math.radians(40.0)))
        await _set_param(gcs, b"ATC_ANGLE_BOOST", 0.0, mavlink.MAV_PARAM_TYPE_INT8)
        assert load_factor_at(40.0) == pytest.approx(1.0, rel=1e-6)
