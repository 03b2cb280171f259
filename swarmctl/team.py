"""The team a policy sees: the BRNN flies the smaller team when pursuers drop out.

The BRNN's parameters are shared across agents and its recurrence runs across the agent
dimension, so a team of any size is a valid input: a lost pursuer is cut out of the
sequence (not merely masked), and the others' actions come from a 2-agent (say) pass.
Policies with one network per agent slot (MADDPG) or no notion of team (the rule-based
pursuer) get the whole state with ``p_active`` as the mask.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import torch

from swarmcore.world import TeamState

__all__ = ["act_on_active", "takes_any_team_size"]


def takes_any_team_size(policy: Any) -> bool:
    return getattr(policy, "algo", None) == "brnn"


def act_on_active(policy: Any, state: TeamState) -> torch.Tensor:
    """``policy.act(state)``, on the active pursuers only where the policy allows it.

    Inactive pursuers' rows are a level hover (they are not flown by these actions)."""
    active = state.p_active[0]
    if not takes_any_team_size(policy) or bool(active.all()) or not bool(active.any()):
        return policy.act(state)
    idx = torch.nonzero(active).squeeze(-1)
    sub = dataclasses.replace(
        state,
        p_pos=state.p_pos[:, idx],
        p_vel=state.p_vel[:, idx],
        p_rpy=state.p_rpy[:, idx],
        p_active=state.p_active[:, idx],
    )
    act_sub = policy.act(sub)
    if not isinstance(act_sub, torch.Tensor) or tuple(act_sub.shape) != tuple(sub.p_pos.shape):
        return act_sub  # the caller's sanity check names the bad shape
    out = torch.zeros_like(state.p_pos, dtype=act_sub.dtype)
    out[..., 0] = math.pi / 2
    out[..., 2] = 1.0
    out[:, idx] = act_sub
    return out
