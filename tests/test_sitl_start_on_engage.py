"""``start_on_engage``: the world waits for the first OFFBOARD setpoint, then plays."""

from __future__ import annotations

import asyncio
import contextlib
import math

from sitl_helpers import Gcs, q_from_euler_ned, sim_sleep, stream_attitude

from sitl_mock.mavlink import MockSitl
from sitl_mock.mavlink.dialect import mavlink
from swarmcore import load_scenario

SPEEDUP = 5.0
CUSTOM = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED


async def test_world_is_paused_until_a_pursuer_is_flown_in_offboard() -> None:
    gcs = Gcs()
    try:
        async with MockSitl(
            load_scenario("3v1-fan"),
            seed=2,
            speedup=SPEEDUP,
            gcs=("127.0.0.1", gcs.port),
            start_on_engage=True,
        ) as sitl:
            await gcs.wait_heartbeat(101)
            e0 = sitl.truth().e_pos[0, 0].clone()
            await sim_sleep(sitl, 2.0)
            assert torch_dist(sitl.truth().e_pos[0, 0], e0) == 0.0, "the evader got a head start"
            assert sitl.world.step_count.item() == 0

            q = q_from_euler_ned(0.0, math.radians(-10.0), 0.0)
            task = asyncio.create_task(stream_attitude(gcs, 1, q, 0.52))
            try:
                await asyncio.sleep(0.05)
                assert await gcs.command_retrying(1, mavlink.MAV_CMD_DO_SET_MODE, CUSTOM, 6, 0) == 0
                await sim_sleep(sitl, 2.0)
            finally:
                task.cancel()
                with contextlib.suppress(asyncio.CancelledError):
                    await task
            assert torch_dist(sitl.truth().e_pos[0, 0], e0) > 5.0, "the world never started"
            assert sitl.world.step_count.item() > 5
    finally:
        gcs.close()


def torch_dist(a: object, b: object) -> float:
    return float((a - b).norm())  # type: ignore[operator]
