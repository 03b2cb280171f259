"""MAVSDK-Python 4 (its native MAVSDK core, an independent MAVLink implementation) flies
a mock PX4 pursuer in offboard attitude mode on the pursuer's own API port."""

from __future__ import annotations

import asyncio
import math

from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
from mavsdk.asyncio.plugins.action import ActionAsync
from mavsdk.asyncio.plugins.offboard import Attitude, OffboardAsync
from mavsdk.asyncio.plugins.telemetry import TelemetryAsync
from sitl_helpers import free_udp_port, sim_sleep

from sitl_mock.mavlink import MockSitl
from swarmcore import load_scenario
from swarmcore.clock import VirtualClock
from swarmcore.frames import geodetic_to_enu

# MAVSDK streams setpoints at 20 Hz of wall time; at this speedup that is 5 Hz of
# simulated time, well inside PX4's 0.5 s / COM_OF_LOSS_T windows. The mock runs on a
# paced lockstep clock (at most this speedup): a loaded host slows its simulated time
# down (more setpoints per simulated second) instead of making it catch up in bursts
# (under load, MAVSDK's offboard stop() once timed out on the scaled clock).
SPEEDUP = 4.0


async def test_mavsdk_flies_a_pursuer_in_offboard_attitude() -> None:
    scenario = load_scenario("5v2")
    base = free_udp_port()
    # Pursuer sysid 3 (instance 2) sends its API link to base + 2: MAVSDK listens there.
    clock = VirtualClock(max_speedup=SPEEDUP)
    async with MockSitl(
        scenario, seed=2, clock=clock, gcs=None, api_base_port=base - 2
    ) as sitl:
        clock.start()
        try:
            assert sitl.api_target_ports[3] == base
            config = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
            async with Mavsdk(config) as mavsdk:
                await mavsdk.add_any_connection(f"udpin://127.0.0.1:{base}")
                system = await mavsdk.first_autopilot(timeout_s=10.0)
                assert system is not None
                assert await system.get_system_id() == 3
                # Keep the plugins referenced: a collected plugin stops its setpoint stream.
                telemetry, action, offboard = (
                    TelemetryAsync(system),
                    ActionAsync(system),
                    OffboardAsync(system),
                )

                async def first_fix() -> object:
                    async for pos in telemetry.subscribe_position():
                        if math.isfinite(pos.latitude_deg):
                            return pos
                    raise AssertionError("position stream ended")

                pos = await asyncio.wait_for(first_fix(), 10.0)
                e, n, _ = geodetic_to_enu(
                    pos.latitude_deg, pos.longitude_deg, pos.absolute_altitude_m, scenario.origin
                )
                truth = sitl.truth().p_pos[0, 2].tolist()
                assert math.hypot(e - truth[0], n - truth[1]) < 5.0
                assert abs(pos.relative_altitude_m - truth[2]) < 5.0

                await action.arm()
                hover = scenario.pursuer.hover_thrust
                tilt_deg = 20.0
                # Nose down, heading west (NED yaw 270 deg): the vehicle must fly -x in ENU.
                level_thrust = hover / math.cos(math.radians(tilt_deg))
                await offboard.set_attitude(Attitude(0.0, -tilt_deg, 270.0, level_thrust))
                await offboard.start()
                assert await offboard.is_active()
                start = sitl.truth().p_pos[0, 2].tolist()
                await sim_sleep(sitl, 5.0)
                end = sitl.truth().p_pos[0, 2].tolist()
                assert sitl.vehicle(3).mode.name == "OFFBOARD"
                dx, dy, dz = (end[i] - start[i] for i in range(3))
                assert dx < -10.0
                assert abs(dy) < 0.3 * abs(dx) and abs(dz) < 0.5 * abs(dx)
                assert sitl.vehicle(3).counters.setpoints > 5

                await offboard.stop()
                assert sitl.vehicle(3).mode.name == "AUTO.LOITER"
                assert sitl.vehicle(3).armed
                # The other pursuers never saw the client (their own ports, nobody listening).
                assert all(sitl.vehicle(s).mode.name == "AUTO.LOITER" for s in (1, 2, 4, 5))
        finally:
            await clock.stop()
