"""Evaluation: N seeded episodes per policy, batched, every policy on the same seeds.

Every method (rule-based, BRNN, MADDPG, a checkpoint file) goes through this one module.
Episode ``k`` of an evaluation with seed ``S`` is fixed by ``S`` alone: the world draws
its deployments and its noise from its own generator for the whole batch at every step,
whatever the policy does, so two policies meet identical deployments and identical
perturbations. Episodes are never reset mid-evaluation.

Evaluations larger than ``chunk`` episodes (``MAX_BATCH`` unless given) run in chunks,
chunk ``i`` with seed ``S + 1_000_003 i``. Every (policy, chunk) is one task of an
:class:`~policy.executor.Executor` (``eval --ray`` spreads them over Ray workers); a
chunk's figures depend on its seed and size alone, so they are the same whichever runs it.
"""

from __future__ import annotations

import json
import math
import uuid
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field

import numpy as np
import torch
from safetensors.torch import save as st_save

from policy.base import Policy
from policy.drag_comp import DragCompensated
from policy.evader_net import LearnedEvader, load_evader, resolve_evader
from policy.executor import Executor, LocalExecutor, cached
from policy.learned import LearnedPolicy, load_policy
from swarmcore.randomization import RandomizationConfig
from swarmcore.scenario import Scenario
from swarmcore.team_loss import TeamLoss
from swarmcore.world import BatchedWorld, Outcome

__all__ = ["EvalResult", "evaluate", "mean_ci95", "wilson_interval"]

#: Episodes stepped together; larger evaluations run in chunks of this many.
MAX_BATCH = 2048


def wilson_interval(successes: int, n: int, z: float = 1.959964) -> tuple[float, float]:
    """95 % Wilson score interval of a binomial proportion."""
    if n <= 0:
        return (0.0, 1.0)
    p = successes / n
    denom = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return (max(0.0, centre - half), min(1.0, centre + half))


def mean_ci95(values: Sequence[float]) -> tuple[float | None, tuple[float, float] | None]:
    """Mean and normal-approximation 95 % interval of the mean (None when empty)."""
    n = len(values)
    if n == 0:
        return None, None
    mean = sum(values) / n
    if n == 1:
        return mean, (mean, mean)
    var = sum((v - mean) ** 2 for v in values) / (n - 1)
    half = 1.959964 * math.sqrt(var / n)
    return mean, (mean - half, mean + half)


@dataclass
class EvalResult:
    """One policy on one scenario: the figures of the paper's Tables 2-4."""

    scenario: str
    scenario_version: int
    policy: str
    episodes: int
    seed: int
    successes: int
    success_rate: float
    success_ci95: tuple[float, float]
    escape_rate: float
    timeout_rate: float
    capture_time_s_mean: float | None
    capture_time_s_ci95: tuple[float, float] | None
    paper_success: float | None = None
    paper_capture_time_s: float | None = None
    evader: str = "threat"
    dynamics: str = "pointmass"
    team_loss: str | None = None
    #: sha256 of the checkpoint files flown (None: a scripted pursuer or evader), so that
    #: a saved table says which shipped checkpoint it came from
    checkpoint_sha256: str | None = None
    evader_sha256: str | None = None
    capture_times_s: list[float] = field(default_factory=list, repr=False)

    def to_json(self) -> dict[str, object]:
        out = asdict(self)
        out.pop("capture_times_s")
        return out


def _run_chunk(
    scenario: Scenario,
    policy: Policy,
    batch: int,
    seed: int,
    device: str,
    randomization: RandomizationConfig | None = None,
    team_loss: TeamLoss | None = None,
    dynamics: str = "pointmass",
    evader: LearnedEvader | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    world = BatchedWorld(
        scenario,
        batch,
        seed=seed,
        device=device,
        randomization=randomization,
        team_loss=team_loss,
        dynamics=dynamics,
        evader_policy=evader,
    )
    with torch.inference_mode():
        for _ in range(world.max_steps):
            world.step(policy.act(world.observed_state()))
            if not bool(world.running.any()):
                break
    return world.outcome.cpu(), world.capture_time_s().cpu()


@dataclass(frozen=True)
class _Fleet:
    """What every chunk of an evaluation shares: the scenario and the policies, each a
    checkpoint (safetensors bytes and its label) or a scripted policy object."""

    key: str
    scenario_json: str
    policies: tuple[tuple[str, bytes] | _DragFF | Policy, ...]
    device: str
    randomization: RandomizationConfig | None = None
    team_loss: TeamLoss | None = None
    dynamics: str = "pointmass"
    evader: tuple[str, bytes] | None = None  # a learned evader: its label and checkpoint


@dataclass(frozen=True)
class _Chunk:
    policy: int
    episodes: int
    seed: int


@dataclass(frozen=True)
class _DragFF:
    """A :class:`~policy.drag_comp.DragCompensated` policy, its inner one portable."""

    inner: tuple[str, bytes] | Policy


def _portable(policy: Policy) -> tuple[str, bytes] | _DragFF | Policy:
    """A learned policy as its checkpoint bytes (weights and metadata, exact)."""
    if isinstance(policy, DragCompensated):
        inner = _portable(policy.inner)
        assert not isinstance(inner, _DragFF)  # DragCompensated refuses a compensated inner
        return _DragFF(inner)
    if not isinstance(policy, LearnedPolicy):
        return policy
    tensors = {f"actor.{k}": v.detach().contiguous() for k, v in policy.actor.state_dict().items()}
    return (policy.name, st_save(tensors, metadata={"swarmctl": json.dumps(policy.meta)}))


def _fly_chunk(fleet: _Fleet, chunk: _Chunk) -> tuple[np.ndarray, np.ndarray]:
    """One chunk of episodes of one policy (an executor task)."""

    def build() -> tuple[Scenario, list[Policy], LearnedEvader | None]:
        sc = Scenario.model_validate_json(fleet.scenario_json)

        def rebuild(p: tuple[str, bytes] | _DragFF | Policy) -> Policy:
            if isinstance(p, _DragFF):
                return DragCompensated(rebuild(p.inner), sc)
            return load_policy(p[1], sc, name=p[0]) if isinstance(p, tuple) else p

        pols = [rebuild(p) for p in fleet.policies]
        ev = None if fleet.evader is None else load_evader(fleet.evader[1], name=fleet.evader[0])
        return sc, pols, ev

    sc, pols, ev = cached(fleet.key, build)
    o, t = _run_chunk(
        sc,
        pols[chunk.policy],
        chunk.episodes,
        chunk.seed,
        fleet.device,
        fleet.randomization,
        fleet.team_loss,
        fleet.dynamics,
        ev,
    )
    return o.numpy(), t.numpy()


def evaluate(
    scenario: Scenario,
    policies: Sequence[Policy],
    *,
    episodes: int,
    seed: int = 0,
    device: str = "cpu",
    on_chunk: Callable[[str, int], None] | None = None,
    randomization: RandomizationConfig | None = None,
    team_loss: TeamLoss | None = None,
    executor: Executor | None = None,
    chunk: int = MAX_BATCH,
    dynamics: str = "pointmass",
    evader: LearnedEvader | None = None,
) -> list[EvalResult]:
    """Run ``episodes`` episodes of ``scenario`` for each policy, on the same seeds.

    ``on_chunk(policy_name, episodes_done)`` is called after each chunk (progress).
    ``randomization`` / ``team_loss``: the world's options (``swarmcore.world``); the
    evader is the scenario's (``swarmcore.evader.with_evader``).
    ``executor`` runs the chunks of ``chunk`` episodes (default: in this process).
    ``dynamics``: the pursuers' model, ``"pointmass"`` or ``"multirotor"``
    (``swarmcore.world.DYNAMICS``; the multirotor's default airframe).
    ``evader``: the network of a scenario whose evader is ``learned`` (None: the one
    shipped for the scenario, ``policy.evader_net.resolve_evader``); refused otherwise.
    """
    if episodes < 1:
        raise ValueError(f"episodes must be at least 1, got {episodes}")
    if chunk < 1:
        raise ValueError(f"chunk must be at least 1 episode, got {chunk}")
    learned = scenario.evader.strategy == "learned"
    if evader is not None and not learned:
        raise ValueError(
            f"a learned evader was given but {scenario.name} flies the "
            f"{scenario.evader.strategy!r} evader (swarmcore.evader.with_evader)"
        )
    if learned and evader is None:
        evader = resolve_evader(None, scenario)
    executor = executor or LocalExecutor()
    # A fresh key per evaluation: a worker builds this evaluation's policies once.
    fleet = _Fleet(
        uuid.uuid4().hex,
        scenario.model_dump_json(),
        tuple(_portable(p) for p in policies),
        device,
        randomization,
        team_loss,
        dynamics,
        None if evader is None else (evader.name, evader.to_bytes()),
    )
    sizes = [min(chunk, episodes - start) for start in range(0, episodes, chunk)]
    tasks = [
        _Chunk(i, n, seed + 1_000_003 * k)
        for i in range(len(policies))
        for k, n in enumerate(sizes)
    ]
    done_by_policy = [0] * len(policies)

    def progress(t: int) -> None:
        i = tasks[t].policy
        done_by_policy[i] += tasks[t].episodes
        if on_chunk is not None:
            on_chunk(policies[i].name, done_by_policy[i])

    flown = executor.map(_fly_chunk, fleet, tasks, on_done=progress)
    results = []
    for i, policy in enumerate(policies):
        mine = [f for t, f in zip(tasks, flown, strict=True) if t.policy == i]
        outcome = torch.from_numpy(np.concatenate([o for o, _ in mine]))
        time_s = torch.from_numpy(np.concatenate([t for _, t in mine]))
        succ = int((outcome == int(Outcome.CAPTURED)).sum())
        ct = time_s[~torch.isnan(time_s)].tolist()
        mean, ci = mean_ci95(ct)
        paper = scenario.paper
        results.append(
            EvalResult(
                scenario=scenario.name,
                scenario_version=scenario.version,
                policy=policy.name,
                episodes=episodes,
                seed=seed,
                successes=succ,
                success_rate=succ / episodes,
                success_ci95=wilson_interval(succ, episodes),
                escape_rate=int((outcome == int(Outcome.ESCAPED)).sum()) / episodes,
                timeout_rate=int((outcome == int(Outcome.TIMEOUT)).sum()) / episodes,
                capture_time_s_mean=mean,
                capture_time_s_ci95=ci,
                paper_success=paper.get(f"{policy.name}_success"),
                paper_capture_time_s=paper.get(f"{policy.name}_capture_time_s"),
                evader=scenario.evader.strategy if evader is None else evader.name,
                dynamics=(
                    dynamics if dynamics != "pointmass" or randomization is None else "randomized"
                ),
                team_loss=None if team_loss is None else team_loss.label,
                checkpoint_sha256=getattr(policy, "sha256", None),
                evader_sha256=None if evader is None else evader.sha256,
                capture_times_s=ct,
            )
        )
    return results
