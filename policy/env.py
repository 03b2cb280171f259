"""The batched training env: hundreds of episodes of one scenario stepped together.

It wraps :class:`~swarmcore.world.BatchedWorld` with the observation builder, the
action head and the reward. Finished episodes are reset in place after every step; the
transition of a finished episode keeps its *terminal* observation (``next_obs``) while
``obs`` (what the policy sees next) is already the new episode's first one.

``terminal`` is true only for episodes that ended by capture or escape: an episode cut
by the time limit is bootstrapped by the trainer (its ``next_obs`` is a real state of
an unfinished pursuit).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch

from policy.action_head import ActionHead, unit_to_action
from policy.obs import ObsSpec, build_observations
from policy.reward import RewardConfig, compute_reward
from swarmcore.randomization import RandomizationConfig
from swarmcore.scenario import Scenario
from swarmcore.team_loss import TeamDropout, TeamLoss
from swarmcore.world import BatchedWorld, Outcome, limits_of

__all__ = ["EpisodeStats", "PursuitEnv", "Transition"]


@dataclass(frozen=True)
class Transition:
    """One step of every episode; ``next_obs`` is terminal where ``done``."""

    obs: torch.Tensor  # (B, Np, F)
    action: torch.Tensor  # (B, Np, 3) network outputs in [-1, 1]
    reward: torch.Tensor  # (B, Np)
    next_obs: torch.Tensor  # (B, Np, F)
    terminal: torch.Tensor  # (B,) ended by capture or escape (no bootstrap)
    done: torch.Tensor  # (B,) ended for any reason (the episode was reset)
    mask: torch.Tensor  # (B, Np) pursuers active at the step's start
    #: (B,) env steps the reward sums over (``None``: one); an n-step transition
    #: (``policy.replay.NStep``) bootstraps with ``gamma ** steps``.
    steps: torch.Tensor | None = None


@dataclass
class EpisodeStats:
    """Episodes finished since the last ``drain``."""

    returns: list[float] = field(default_factory=list)
    success: list[bool] = field(default_factory=list)
    capture_time_s: list[float] = field(default_factory=list)
    length: list[int] = field(default_factory=list)

    def drain(self) -> EpisodeStats:
        out = EpisodeStats(self.returns, self.success, self.capture_time_s, self.length)
        self.returns, self.success, self.capture_time_s, self.length = [], [], [], []
        return out


class PursuitEnv:
    """``batch`` pursuit episodes with observations, unit actions and rewards."""

    def __init__(
        self,
        scenario: Scenario,
        batch: int,
        *,
        seed: int = 0,
        reward: RewardConfig | None = None,
        head: ActionHead = "thrust",
        device: str | torch.device = "cpu",
        randomization: RandomizationConfig | None = None,
        team_loss: TeamLoss | TeamDropout | None = None,
    ) -> None:
        """``randomization`` / ``team_loss``: the world's options (``swarmcore.world``);
        the policy observes ``observed_state()``, the reward is paid on the true state."""
        self.scenario = scenario
        self.world = BatchedWorld(
            scenario,
            batch,
            seed=seed,
            device=device,
            randomization=randomization,
            team_loss=team_loss,
        )
        self.spec = ObsSpec.from_scenario(scenario)
        self.reward_cfg = reward or RewardConfig()
        self.head: ActionHead = head
        self.limits = limits_of(scenario.pursuer)
        self.batch = batch
        self.device = self.world.device
        self._return = torch.zeros(batch, device=self.device)
        self.stats = EpisodeStats()
        self.episodes_done = 0
        self.obs = self.observe()

    @property
    def n_pursuers(self) -> int:
        return self.scenario.n_pursuers

    def observe(self) -> torch.Tensor:
        return build_observations(self.world.observed_state(), self.spec)

    def step(self, unit_action: torch.Tensor) -> Transition:
        """Apply network outputs ``(B, Np, 3)``, reset finished episodes, return the step."""
        world = self.world
        before = world.team_state()
        obs = self.obs
        result = world.step(unit_to_action(unit_action, self.limits, self.head))
        after = world.team_state()
        reward = compute_reward(before, after, result, self.scenario, self.reward_cfg)
        next_obs = build_observations(world.observed_state(), self.spec)
        done = result.done
        terminal = done & ~result.truncated
        self._return += reward.mean(dim=1)
        if bool(done.any()):
            self._record(done)
            world.reset(done)
            self._return = torch.where(done, 0.0, self._return)
            self.obs = self.observe()
        else:
            self.obs = next_obs
        return Transition(
            obs=obs,
            action=unit_action,
            reward=reward,
            next_obs=next_obs,
            terminal=terminal,
            done=done,
            mask=before.p_active,
        )

    def _record(self, done: torch.Tensor) -> None:
        world = self.world
        idx = done.nonzero().flatten()
        outcome = world.outcome[idx]
        cap_t = world.capture_time_s()[idx]
        steps = world.step_count[idx]
        rets = self._return[idx]
        for k in range(idx.numel()):
            ok = int(outcome[k]) == int(Outcome.CAPTURED)
            self.stats.returns.append(float(rets[k]))
            self.stats.success.append(ok)
            self.stats.length.append(int(steps[k]))
            if ok:
                self.stats.capture_time_s.append(float(cap_t[k]))
        self.episodes_done += idx.numel()
