"""The greedy training probe (no noise, fresh seeded episodes) and how probes rank for
``best.safetensors``; shared by ``policy.train`` and ``policy.es``."""

from __future__ import annotations

import math

import torch
from torch import nn

from policy.action_head import ActionHead, unit_to_action
from policy.memory import VelocityMemory
from policy.obs import ObsSpec, build_observations
from swarmcore.randomization import RandomizationConfig
from swarmcore.scenario import Scenario
from swarmcore.team_loss import TeamDropout
from swarmcore.world import BatchedWorld, Outcome, limits_of

__all__ = ["probe"]


def probe(
    actor: nn.Module,
    scenario: Scenario,
    spec: ObsSpec,
    head: ActionHead,
    n: int,
    seed: int,
    device: torch.device,
    randomization: RandomizationConfig | None = None,
    dropout: TeamDropout | None = None,
) -> tuple[float, float]:
    """Greedy success rate and mean capture time on ``n`` fresh episodes (a training probe;
    reported figures come from ``policy.evaluate``), in the training's world options."""
    world = BatchedWorld(
        scenario, n, seed=seed, device=device, randomization=randomization, team_loss=dropout
    )
    limits = limits_of(scenario.pursuer)
    memory = VelocityMemory(spec)
    with torch.inference_mode():
        for _ in range(world.max_steps):
            if not bool(world.running.any()):
                break
            obs = build_observations(memory(world.observed_state()), spec)
            world.step(unit_to_action(actor(obs), limits, head))
    ok = world.outcome == int(Outcome.CAPTURED)
    t = world.capture_time_s()[ok]
    return float(ok.float().mean()), float(t.mean()) if t.numel() else math.nan


def _probe_key(
    success: float, capture_time_s: float, min_success: float | None
) -> tuple[float, ...]:
    """Rank of a probe for ``best.safetensors`` (higher is better; see
    ``TrainConfig.probe_min_success``)."""
    fast = -capture_time_s if not math.isnan(capture_time_s) else -math.inf
    if min_success is None:
        return (success, fast)
    if success >= min_success:
        return (1.0, fast, success)
    return (0.0, success, fast)
