"""A ring buffer of batched transitions, all tensors preallocated (no Python objects).

One ``add`` stores the ``B`` transitions of an env step; ``sample`` draws a uniform
minibatch with the buffer's own generator, so a seed fixes training.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from policy.env import Transition

__all__ = ["Batch", "ReplayBuffer"]


@dataclass(frozen=True)
class Batch:
    obs: torch.Tensor  # (M, Np, F)
    action: torch.Tensor  # (M, Np, 3)
    reward: torch.Tensor  # (M, Np)
    next_obs: torch.Tensor  # (M, Np, F)
    not_terminal: torch.Tensor  # (M,) 1.0 where the target bootstraps
    mask: torch.Tensor  # (M, Np) 1.0 for active pursuers


class ReplayBuffer:
    def __init__(
        self,
        capacity: int,
        n_agents: int,
        n_features: int,
        *,
        seed: int = 0,
        device: str | torch.device = "cpu",
    ) -> None:
        if capacity < 1:
            raise ValueError(f"capacity must be at least 1, got {capacity}")
        self.capacity = capacity
        self.device = torch.device(device)
        z = dict(device=self.device)
        self.obs = torch.zeros(capacity, n_agents, n_features, **z)
        self.next_obs = torch.zeros(capacity, n_agents, n_features, **z)
        self.action = torch.zeros(capacity, n_agents, 3, **z)
        self.reward = torch.zeros(capacity, n_agents, **z)
        self.not_terminal = torch.zeros(capacity, **z)
        self.mask = torch.zeros(capacity, n_agents, **z)
        self.size = 0
        self.pos = 0
        self.generator = torch.Generator(device=self.device)
        self.generator.manual_seed(seed)

    def __len__(self) -> int:
        return self.size

    def add(self, tr: Transition) -> None:
        n = tr.obs.shape[0]
        idx = (self.pos + torch.arange(n, device=self.device)) % self.capacity
        self.obs[idx] = tr.obs
        self.next_obs[idx] = tr.next_obs
        self.action[idx] = tr.action
        self.reward[idx] = tr.reward
        self.not_terminal[idx] = (~tr.terminal).float()
        self.mask[idx] = tr.mask.float()
        self.pos = (self.pos + n) % self.capacity
        self.size = min(self.size + n, self.capacity)

    def sample(self, m: int) -> Batch:
        if self.size == 0:
            raise ValueError("cannot sample from an empty replay buffer")
        idx = torch.randint(0, self.size, (m,), generator=self.generator, device=self.device)
        return Batch(
            obs=self.obs[idx],
            action=self.action[idx],
            reward=self.reward[idx],
            next_obs=self.next_obs[idx],
            not_terminal=self.not_terminal[idx],
            mask=self.mask[idx],
        )
