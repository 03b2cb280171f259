"""The mock's episode lifecycle and the autopilot's own return and land modes."""

from __future__ import annotations

import asyncio
import contextlib
import math

from sitl_helpers import (
    SIM_SETPOINT_PERIOD_S,
    Gcs,
    lockstep_fleet,
    q_from_euler_ned,
    sim_sleep,
    stream_attitude,
)

from sitl_mock.mavlink import MockSitl
from sitl_mock.mavlink.dialect import mavlink
from swarmcore import load_scenario
from swarmcore.world import Outcome

SPEEDUP = 10.0
CUSTOM = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED


async def test_pursuers_keep_flying_after_the_episode_and_reset_redeploys() -> None:
    sc = load_scenario("3v1-fan")
    sc = sc.model_copy(update={"timing": sc.timing.model_copy(update={"max_time_s": 1.0})})
    # On a paced lockstep clock, the setpoints streamed in simulated time: a loaded host
    # cannot starve the stream into PX4's offboard-loss failsafe.
    async with lockstep_fleet(sc, max_speedup=SPEEDUP) as (sitl, gcs):
        q = q_from_euler_ned(0.0, math.radians(-20.0), 0.0)
        period = SIM_SETPOINT_PERIOD_S
        task = asyncio.create_task(stream_attitude(gcs, 1, q, 0.55, period, clock=sitl.clock))
        try:
            await asyncio.sleep(0.05)
            assert await gcs.command_retrying(1, mavlink.MAV_CMD_DO_SET_MODE, CUSTOM, 6, 0) == 0
            while sitl.outcome is Outcome.RUNNING:
                await asyncio.sleep(0.02)
            assert sitl.outcome is Outcome.TIMEOUT
            frozen_t = float(sitl.world.t_s[0])
            y0 = float(sitl.truth().p_pos[0, 0, 1])
            await sim_sleep(sitl, 2.0)
            # The world's clock stopped with the episode; the vehicle did not.
            assert float(sitl.world.t_s[0]) == frozen_t
            assert float(sitl.truth().p_pos[0, 0, 1]) > y0 + 2.0
            assert sitl.free_flight_steps > 0
        finally:
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await task
        before = sitl.truth().p_pos[0].clone()
        sitl.reset_episode()
        assert sitl.outcome is Outcome.RUNNING
        assert float((sitl.truth().p_pos[0] - before).norm(dim=-1).min()) > 1.0
        assert all(v.mode.name == "AUTO.LOITER" and v.armed for v in sitl.pursuers)


async def test_return_to_launch_and_land() -> None:
    gcs = Gcs()
    try:
        async with MockSitl(
            load_scenario("5v2"), seed=7, speedup=SPEEDUP, gcs=("127.0.0.1", gcs.port)
        ) as sitl:
            await gcs.wait_heartbeat(1)
            r0 = math.hypot(*sitl.truth().p_pos[0, 0, :2].tolist())
            z0 = float(sitl.truth().p_pos[0, 1, 2])
            assert await gcs.command(1, mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH) == 0
            assert await gcs.command(2, mavlink.MAV_CMD_NAV_LAND) == 0
            assert (await gcs.wait_heartbeat(1)).custom_mode == (4 << 16) | (5 << 24)
            assert (await gcs.wait_heartbeat(2)).custom_mode == (4 << 16) | (6 << 24)
            await sim_sleep(sitl, 10.0)
            assert math.hypot(*sitl.truth().p_pos[0, 0, :2].tolist()) < r0 - 40.0
            assert float(sitl.truth().p_pos[0, 1, 2]) < z0 - 20.0
    finally:
        gcs.close()
