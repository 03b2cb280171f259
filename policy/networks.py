"""The BRNN actor-critic (paper §3.2, Figs. 4-5; BiCNet-style).

Both networks are one set of parameters shared by every agent: a per-agent encoder, a
bidirectional GRU run *across the agent dimension* (the agents are the GRU's sequence,
so information flows both ways along the team, the paper's communication channel), and
a per-agent head on the encoder output concatenated with the GRU output. Because
nothing depends on the number of agents, a network trained with ``Np`` pursuers runs
any team size.

Agent order along the GRU (a decision): the pursuers' index order, as the world and the
bridge number them. Deployments number pursuers along the fan or around the polygon, so
neighbours in the sequence are neighbours in the formation; an inactive pursuer keeps
its place with an all-zero observation (its ``active`` feature is 0).
"""

from __future__ import annotations

import torch
from torch import nn

__all__ = ["BRNNActor", "BRNNCritic", "mlp"]


def mlp(sizes: list[int], out_act: nn.Module | None = None) -> nn.Sequential:
    layers: list[nn.Module] = []
    for k in range(len(sizes) - 1):
        layers.append(nn.Linear(sizes[k], sizes[k + 1]))
        if k < len(sizes) - 2:
            layers.append(nn.ReLU())
    if out_act is not None:
        layers.append(out_act)
    return nn.Sequential(*layers)


class _AgentGRU(nn.Module):
    """Encoder, bidirectional GRU across agents, per-agent head: ``(B, N, in) -> (B, N, out)``."""

    def __init__(self, n_in: int, n_out: int, hidden: int) -> None:
        super().__init__()
        self.encoder = mlp([n_in, hidden, hidden])
        self.gru = nn.GRU(hidden, hidden, batch_first=True, bidirectional=True)
        self.head = mlp([3 * hidden, hidden, n_out])

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = torch.relu(self.encoder(x))
        comm, _ = self.gru(h)
        return self.head(torch.cat((h, comm), dim=-1))


class BRNNActor(nn.Module):
    """``(B, N, F)`` observations -> ``(B, N, 3)`` actions in ``[-1, 1]``."""

    def __init__(self, n_features: int, hidden: int = 64) -> None:
        super().__init__()
        self.net = _AgentGRU(n_features, 3, hidden)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self.net(obs))


class BRNNCritic(nn.Module):
    """``(B, N, F)`` observations and ``(B, N, 3)`` actions -> ``(B, N)`` per-agent Q values.

    Each agent's Q sees every agent's action through the GRU, so the actor's gradient
    reaches agent j's action from every agent's Q (paper eq. 23).
    """

    def __init__(self, n_features: int, hidden: int = 64) -> None:
        super().__init__()
        self.net = _AgentGRU(n_features + 3, 1, hidden)

    def forward(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return self.net(torch.cat((obs, action), dim=-1)).squeeze(-1)
