"""The safety layer in the whole loop: a policy that flies every pursuer straight out of
the arena, through the bridge, over MAVLink, against the mock SITL (with speedup)."""

from __future__ import annotations

import math

import numpy as np
import torch
from conftest import LOCKSTEP

from swarmcore.scenario import load_scenario
from swarmcore.world import TeamState
from swarmctl.embedded import fly_embedded
from swarmctl.engagement import EngagementConfig

torch.set_num_threads(1)
FAST = EngagementConfig(discover_timeout_s=5.0, position_timeout_s=5.0)


class FlyOut:
    """Full tilt, radially outward from the arena centre, level."""

    name = "fly-out"

    def __init__(self, tilt_rad: float) -> None:
        self.theta = math.pi / 2 - tilt_rad

    def act(self, state: TeamState) -> torch.Tensor:
        p = state.p_pos[0]
        psi = torch.atan2(p[:, 1], p[:, 0])
        theta = torch.full_like(psi, self.theta)
        n = torch.full_like(psi, 1.0 / math.sin(self.theta))
        return torch.stack((theta, psi, n), -1).unsqueeze(0)


async def test_a_policy_flying_out_is_kept_inside_the_arena_through_the_bridge() -> None:
    sc = load_scenario("3v1-triangle")
    sc = sc.model_copy(update={"timing": sc.timing.model_copy(update={"max_time_s": 40.0})})
    policy = FlyOut(math.radians(sc.pursuer.tilt_max_deg))
    result = await fly_embedded(sc, policy, seed=1, speedup=LOCKSTEP, config=FAST)
    assert result.outcome in ("timeout", "escaped"), result.reason
    r = [float(np.linalg.norm(p[:, :2], axis=1).max()) for _, p, _ in result.trajectory]
    assert max(r) > sc.arena.radius_m - 100.0  # it did fly out to the fence
    assert max(r) <= sc.arena.radius_m
    safety = result.loop["safety"]
    assert safety["geofence_corrections"] > 0
    assert result.loop["policy_errors"] == 0  # in bounds: the layer, not the fallback, acted
