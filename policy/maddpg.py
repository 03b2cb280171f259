"""MADDPG (Lowe et al. 2017), the learned baseline: per-agent actors, centralised critics.

Actor i sees only its own observation; critic i sees every agent's observation and
action. Nothing is shared between agents, so a checkpoint flies exactly the team size it
was trained with. The ``Np`` networks of each kind are evaluated together as one batched
matrix product (``AgentLinear``) instead of a Python loop over agents. Env, replay
buffer, DDPG update and evaluation are the BRNN's (``policy.ddpg``): only these
networks differ.
"""

from __future__ import annotations

import math

import torch
from torch import nn

__all__ = ["AgentLinear", "MADDPGActor", "MADDPGCritic"]


class AgentLinear(nn.Module):
    """``Np`` independent linear layers: ``(B, Np, in) -> (B, Np, out)``."""

    def __init__(self, n_agents: int, n_in: int, n_out: int) -> None:
        super().__init__()
        bound = 1.0 / math.sqrt(n_in)
        self.weight = nn.Parameter(torch.empty(n_agents, n_in, n_out).uniform_(-bound, bound))
        self.bias = nn.Parameter(torch.empty(n_agents, n_out).uniform_(-bound, bound))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.einsum("bni,nio->bno", x, self.weight) + self.bias


def _agent_mlp(n_agents: int, sizes: list[int]) -> nn.Sequential:
    layers: list[nn.Module] = []
    for k in range(len(sizes) - 1):
        layers.append(AgentLinear(n_agents, sizes[k], sizes[k + 1]))
        if k < len(sizes) - 2:
            layers.append(nn.ReLU())
    return nn.Sequential(*layers)


class MADDPGActor(nn.Module):
    """Decentralised: ``(B, Np, F) -> (B, Np, 3)``, agent i from its own row only."""

    def __init__(self, n_agents: int, n_features: int, hidden: int = 64) -> None:
        super().__init__()
        self.n_agents = n_agents
        self.net = _agent_mlp(n_agents, [n_features, hidden, hidden, 3])

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self.net(obs))


class MADDPGCritic(nn.Module):
    """Centralised: Q_i from every agent's observation and action, ``(B, Np)``."""

    def __init__(self, n_agents: int, n_features: int, hidden: int = 64) -> None:
        super().__init__()
        self.n_agents = n_agents
        self.net = _agent_mlp(n_agents, [n_agents * (n_features + 3), 2 * hidden, hidden, 1])

    def forward(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        joint = torch.cat((obs, action), dim=-1).flatten(1)  # (B, Np*(F+3))
        x = joint.unsqueeze(1).expand(-1, self.n_agents, -1)
        return self.net(x).squeeze(-1)
