"""A ring buffer of batched transitions, all tensors preallocated (no Python objects),
and the n-step return accumulator that feeds it.

One ``add`` stores the ``B`` transitions of an env step; ``sample`` draws a uniform
minibatch with the buffer's own generator, so a seed fixes training.

``NStep`` turns the env's one-step transitions into n-step ones: the reward is
``sum_k gamma^k r_{t+k}`` over the next ``n`` steps or up to the end of the episode,
whichever comes first, ``next_obs`` is the observation after the last of those steps and
``steps`` how many there were, so the critic's target bootstraps with
``gamma ** steps`` (and not at all after a capture or escape). With ``n = 1`` it passes
transitions through unchanged.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, replace
from typing import Any

import torch

from policy.env import Transition

__all__ = ["Batch", "NStep", "ReplayBuffer"]


@dataclass(frozen=True)
class Batch:
    obs: torch.Tensor  # (M, Np, F)
    action: torch.Tensor  # (M, Np, 3)
    reward: torch.Tensor  # (M, Np)
    next_obs: torch.Tensor  # (M, Np, F)
    not_terminal: torch.Tensor  # (M,) 1.0 where the target bootstraps
    mask: torch.Tensor  # (M, Np) 1.0 for active pursuers
    steps: torch.Tensor  # (M,) env steps the reward sums over: bootstrap with gamma**steps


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
        z: dict[str, Any] = dict(device=self.device)
        self.obs = torch.zeros(capacity, n_agents, n_features, **z)
        self.next_obs = torch.zeros(capacity, n_agents, n_features, **z)
        self.action = torch.zeros(capacity, n_agents, 3, **z)
        self.reward = torch.zeros(capacity, n_agents, **z)
        self.not_terminal = torch.zeros(capacity, **z)
        self.mask = torch.zeros(capacity, n_agents, **z)
        self.steps = torch.ones(capacity, **z)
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
        self.steps[idx] = 1.0 if tr.steps is None else tr.steps.float()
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
            steps=self.steps[idx],
        )


class NStep:
    """Accumulates ``n``-step transitions from an env's one-step ones (see the module doc).

    ``push`` takes the transition of one env step and returns the n-step transition that
    starts ``n - 1`` steps earlier, once there is one (``None`` before). Transitions
    still in the window when training stops are dropped.
    """

    def __init__(self, n: int, gamma: float) -> None:
        if n < 1:
            raise ValueError(f"n-step returns need n >= 1, got {n}")
        if not 0 < gamma <= 1:
            raise ValueError(f"gamma must be in (0, 1], got {gamma}")
        self.n, self.gamma = n, gamma
        self.window: deque[Transition] = deque()

    def push(self, tr: Transition) -> Transition | None:
        if self.n == 1:
            return tr
        self.window.append(tr)
        if len(self.window) < self.n:
            return None
        first = self.window.popleft()
        reward = first.reward.clone()
        next_obs, terminal = first.next_obs.clone(), first.terminal.clone()
        done = first.done.clone()
        steps = torch.ones_like(first.reward[:, 0])
        open_ = ~first.done  # episodes that have not ended inside the window yet
        for k, later in enumerate(self.window, start=1):
            if not bool(open_.any()):
                break
            o = open_.unsqueeze(1)
            reward = torch.where(o, reward + self.gamma**k * later.reward, reward)
            next_obs = torch.where(o.unsqueeze(2), later.next_obs, next_obs)
            terminal = torch.where(open_, later.terminal, terminal)
            done = torch.where(open_, later.done, done)
            steps = torch.where(open_, steps + 1.0, steps)
            open_ = open_ & ~later.done
        return replace(
            first, reward=reward, next_obs=next_obs, terminal=terminal, done=done, steps=steps
        )
