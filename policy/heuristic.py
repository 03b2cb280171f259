"""The paper's rule-based baseline (ref. [35]): each pursuer flies at its nearest evader
at full speed.

"At full speed" is a velocity command of ``v_max`` along the line of sight, flown by the
same velocity loop the evaders use (``swarmcore.kinematics.velocity_to_action``): no
lead, no coordination, no role assignment. That naivety is what the learned policies are
measured against.
"""

from __future__ import annotations

import math

import torch

from swarmcore.kinematics import velocity_to_action
from swarmcore.scenario import Scenario
from swarmcore.world import TeamState, limits_of

__all__ = ["HeuristicPursuer", "InterceptPursuer", "nearest_evader"]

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
        los = los / torch.linalg.vector_norm(los, dim=-1, keepdim=True).clamp_min(1e-9)
        return velocity_to_action(
            state.p_vel, self.limits.v_max_m_s * los, self.gain_1_s, self.limits
        )


class InterceptPursuer:
    """A stronger scripted reference: lead pursuit of the nearest evader.

    Each pursuer flies at full speed toward the point where it would meet its nearest
    evader if that evader kept its velocity (the positive root of
    ``|r + v_e τ| = v_max τ``, time-to-go capped at ``horizon_s``). Not the paper's
    baseline: it is shipped to show how much a policy that uses the evaders' velocities
    can gain over pure pursuit in the frozen world, before any learning.
    """

    name = "intercept"

    def __init__(
        self, scenario: Scenario, *, gain_1_s: float = HEURISTIC_GAIN_1_S, horizon_s: float = 8.0
    ) -> None:
        self.limits = limits_of(scenario.pursuer)
        self.gain_1_s = gain_1_s
        self.horizon_s = horizon_s

    def act(self, state: TeamState) -> torch.Tensor:
        idx, _ = nearest_evader(state)
        gather = idx.unsqueeze(-1).expand(-1, -1, 3)
        e_pos = torch.gather(state.e_pos, 1, gather)
        e_vel = torch.gather(state.e_vel, 1, gather)
        r = e_pos - state.p_pos
        v_p = self.limits.v_max_m_s
        a = (e_vel * e_vel).sum(-1) - v_p * v_p
        b = 2.0 * (r * e_vel).sum(-1)
        c = (r * r).sum(-1)
        disc = (b * b - 4.0 * a * c).clamp_min(0.0)
        # a < 0 when the pursuer is faster: the positive root is (-b - sqrt(disc)) / (2a).
        tau = torch.where(
            a < -1e-6, (-b - disc.sqrt()) / (2.0 * a).clamp(max=-1e-6), c.sqrt() / v_p
        )
        tau = tau.clamp(0.0, self.horizon_s)
        aim = r + e_vel * tau.unsqueeze(-1)
        aim = aim / torch.linalg.vector_norm(aim, dim=-1, keepdim=True).clamp_min(1e-9)
        return velocity_to_action(state.p_vel, v_p * aim, self.gain_1_s, self.limits)
