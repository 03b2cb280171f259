"""The DDPG learner (paper §3.2-3.3, Algorithm 1), shared by BRNN and MADDPG.

Only the networks differ between the two algorithms (``make_networks``); the update is
this one:

- critic: per-agent TD targets ``y_i = r_i + γ (1 - terminal) Q'_i(s', μ'(s'))``
  (eq. 19), squared error averaged over active agents (eq. 21); a time-limit cut is
  not terminal, so it bootstraps; for an n-step transition (``policy.replay.NStep``)
  ``r_i`` is the discounted sum over its ``steps`` and the bootstrap ``γ^steps``;
- actor: ascend ``Σ_i Q_i(s, μ(s))`` with every agent's action taken from the actor, so
  the gradient reaches agent j's action through every agent's Q (eq. 23); optionally
  plus ``anchor_weight`` times the squared distance to a frozen copy of the initial
  (behaviour-cloned) actor, which keeps early updates from undoing what was cloned
  while the critic is still poor;
- target networks with soft update ``κ`` (eq. 24); gradient-norm clipping.
"""

from __future__ import annotations

import copy
from typing import Literal

import torch
from torch import nn

from policy.maddpg import MADDPGActor, MADDPGCritic
from policy.networks import BRNNActor, BRNNCritic
from policy.replay import Batch

__all__ = ["Algo", "DDPGLearner", "make_networks"]

Algo = Literal["brnn", "maddpg"]


def make_networks(
    algo: Algo, n_agents: int, n_features: int, hidden: int
) -> tuple[nn.Module, nn.Module]:
    if algo == "brnn":
        return BRNNActor(n_features, hidden), BRNNCritic(n_features, hidden)
    if algo == "maddpg":
        return MADDPGActor(n_agents, n_features, hidden), MADDPGCritic(n_agents, n_features, hidden)
    raise ValueError(f"unknown algorithm {algo!r}: expected brnn or maddpg")


def _masked_mean(x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    return (x * mask).sum() / mask.sum().clamp_min(1.0)


class DDPGLearner:
    def __init__(
        self,
        actor: nn.Module,
        critic: nn.Module,
        *,
        lr_actor: float,
        lr_critic: float,
        gamma: float,
        tau: float,
        grad_clip: float,
    ) -> None:
        self.actor, self.critic = actor, critic
        self.actor_target = copy.deepcopy(actor).requires_grad_(False)
        self.critic_target = copy.deepcopy(critic).requires_grad_(False)
        self.anchor: nn.Module | None = None
        self.actor_opt = torch.optim.Adam(actor.parameters(), lr=lr_actor)
        self.critic_opt = torch.optim.Adam(critic.parameters(), lr=lr_critic)
        self.gamma, self.tau, self.grad_clip = gamma, tau, grad_clip

    def set_anchor(self) -> None:
        """Freeze the current actor as the anchor (after behaviour cloning); sync targets."""
        self.anchor = copy.deepcopy(self.actor).requires_grad_(False)
        self.actor_target.load_state_dict(self.actor.state_dict())

    def update_critic(self, b: Batch) -> float:
        with torch.no_grad():
            q_next = self.critic_target(b.next_obs, self.actor_target(b.next_obs))
            discount = self.gamma**b.steps * b.not_terminal  # gamma for one-step transitions
            y = b.reward + discount.unsqueeze(1) * q_next
        q = self.critic(b.obs, b.action)
        loss = _masked_mean((q - y) ** 2, b.mask)
        self.critic_opt.zero_grad(set_to_none=True)
        loss.backward()
        nn.utils.clip_grad_norm_(self.critic.parameters(), self.grad_clip)
        self.critic_opt.step()
        return float(loss.detach())

    def update_actor(self, b: Batch, anchor_weight: float, q_weight: float) -> tuple[float, float]:
        act = self.actor(b.obs)
        q = self.critic(b.obs, act)
        # Q scaled by its mean magnitude (TD3+BC): the anchor weight then means the same
        # whatever the reward scale, and a growing Q cannot drown the anchor.
        scale = q.detach().abs().mean().clamp_min(1e-3)
        loss = -q_weight * _masked_mean(q, b.mask) / scale
        anchor_loss = torch.zeros(())
        if self.anchor is not None and anchor_weight > 0:
            with torch.no_grad():
                ref = self.anchor(b.obs)
            anchor_loss = _masked_mean(((act - ref) ** 2).sum(-1), b.mask)
            loss = loss + anchor_weight * anchor_loss
        self.actor_opt.zero_grad(set_to_none=True)
        loss.backward()
        nn.utils.clip_grad_norm_(self.actor.parameters(), self.grad_clip)
        self.actor_opt.step()
        return float(_masked_mean(q.detach(), b.mask)), float(anchor_loss.detach())

    def soft_update(self) -> None:
        with torch.no_grad():
            for net, tgt in ((self.actor, self.actor_target), (self.critic, self.critic_target)):
                for p, pt in zip(net.parameters(), tgt.parameters(), strict=True):
                    pt.lerp_(p, self.tau)

    def bc_step(self, obs: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> float:
        """One behaviour-cloning step of the actor toward demonstrated unit actions."""
        loss = _masked_mean(((self.actor(obs) - target) ** 2).sum(-1), mask)
        self.actor_opt.zero_grad(set_to_none=True)
        loss.backward()
        nn.utils.clip_grad_norm_(self.actor.parameters(), self.grad_clip)
        self.actor_opt.step()
        return float(loss.detach())

    def state_dicts(self) -> dict[str, nn.Module]:
        out: dict[str, nn.Module] = {
            "actor": self.actor,
            "critic": self.critic,
            "actor_target": self.actor_target,
            "critic_target": self.critic_target,
        }
        if self.anchor is not None:
            out["anchor"] = self.anchor
        return out
