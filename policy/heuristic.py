"""The paper's rule-based baseline (ref. [35]): each pursuer flies at its nearest evader
at full speed.

"At full speed" is a velocity command of ``v_max`` along the line of sight, flown by the
same velocity loop the evaders use (``sitl_mock.kinematics.velocity_to_action``): no
lead, no coordination, no role assignment. That naivety is what the learned policies are
measured against.
"""

from __future__ import annotations

import math

import torch

from sitl_mock.kinematics import velocity_to_action
from sitl_mock.scenario import Scenario
from sitl_mock.world import TeamState, limits_of

__all__ = ["HeuristicPursuer", "nearest_evader"]

#: Velocity-loop gain of the rule-based pursuer [1/s]; the evaders fly with theirs.
HEURISTIC_GAIN_1_S = 1.5


def nearest_evader(state: TeamState) -> tuple[torch.Tensor, torch.Tensor]:
    """Index ``(B, Np)`` and distance ``(B, Np)`` of each pursuer's nearest active evader.

    Distances to inactive (captured) evaders are infinite; with no active evader the
    index is 0 and the distance infinite.
    """
    dist = (state.p_pos.unsqueeze(2) - state.e_pos.unsqueeze(1)).norm(dim=-1)  # (B, Np, Ne)
    dist = torch.where(state.e_active.unsqueeze(1), dist, torch.full_like(dist, math.inf))
    d, idx = dist.min(dim=-1)
    return idx, d


class HeuristicPursuer:
    """Pure pursuit of the nearest evader at full speed."""

    name = "heuristic"

    def __init__(self, scenario: Scenario, *, gain_1_s: float = HEURISTIC_GAIN_1_S) -> None:
        self.limits = limits_of(scenario.pursuer)
        self.gain_1_s = gain_1_s

    def act(self, state: TeamState) -> torch.Tensor:
        idx, _ = nearest_evader(state)
        target = torch.gather(state.e_pos, 1, idx.unsqueeze(-1).expand(-1, -1, 3))
        los = target - state.p_pos
        los = los / los.norm(dim=-1, keepdim=True).clamp_min(1e-9)
        return velocity_to_action(state.p_vel, self.limits.v_max_m_s * los, self.gain_1_s, self.limits)
