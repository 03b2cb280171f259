"""Evolution strategies on the episode objective: a fine-tuning stage for capture time.

Why a second learner: DDPG's critic looks ``1 / (1 - γ)`` steps ahead (2 s at γ 0.95 and
0.1 s steps, 10 s with the second stage's γ 0.99), while the capture time of a 3v1 or
5v2 engagement is decided over 40-70 s. The ES gradient (Salimans et al., 2017) needs no
critic and no discount: it scores a perturbed actor by whole episodes. Here the score of
an episode is its capture time, or ``fail_cost_s`` when it is not captured, so success
and speed are one objective in seconds (lower is better). With ``fail_score =
"distance"`` a failure also pays the distance it still had to close at its end over the
pursuers' top speed (:func:`distance_left_m`), so that failures are ranked too: a
population none of whose candidates captures an evader (the shipped MADDPG against a
hovering one) has no gradient from a constant cost.

One generation, every step batched:

1. ``population / 2`` antithetic pairs ``θ ± σ ε`` and the unperturbed ``θ`` are flown
   on the *same* episodes (common random numbers: ``BatchedWorld`` with ``copies``, the
   same deployments and process noise for every candidate), so a candidate's score
   differs from its twin's by what the perturbation did, not by which episodes it drew;
2. scores are centred ranks (fitness shaping: one lucky or unlucky episode does not set
   the step), the gradient estimate is ``Σ (rank⁺ - rank⁻) ε / (P σ)``, and Adam takes
   the step;
3. a greedy probe on seeds disjoint from training and evaluation every
   ``probe_every`` generations; the best probe's actor is ``best.safetensors`` (the
   fastest probe at or above ``min_success``, as in ``policy.train``).

A mixture of evaders (``evaders``, the ``[evaders]`` table of a config: scripted
strategy -> weight): every candidate flies ``episodes`` episodes against each evader,
the same episodes for every candidate (each evader its own seeds), and its score is the
weighted mean of its per-evader scores. The probe flies every evader too; its success is
the *worst* evader's (a policy is as good as its weakest cell), its capture time the
weighted mean of the per-evader means; ``metrics.csv`` has each evader's figures beside.

All candidates are flown through one world of ``(population + 1) × episodes`` episodes
and one batched actor call per step (:class:`policy.candidates.FlatActor`); each step
builds the observations of, and computes actions for, each candidate's running episodes
only (``policy.candidates.running_rows``: in a 5v2 generation most episode-steps are of
episodes that have ended).

Spread over an :class:`~policy.executor.Executor` (``finetune --ray``), the candidates
are cut into one contiguous slice per worker, and each slice flies its own world of the
same episodes (same seed, ``copies`` = its size). A candidate's episodes do not depend
on which others share its world (every draw is per episode and repeated per copy, every
operation per episode or per candidate, and so is the actor call: see
``policy.candidates``), so the scores, the step and the weights are the same bits however
the population is cut (``tests/test_policy_es_ray.py`` checks it).
"""

from __future__ import annotations

import csv
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator
from torch import nn

from policy.action_head import unit_to_action
from policy.candidates import FlatActor
from policy.checkpoint import git_commit, read_checkpoint, write_checkpoint
from policy.errors import TrainingError
from policy.executor import Executor, LocalExecutor, cached, content_key, split
from policy.learned import LearnedPolicy, load_policy
from policy.memory import VelocityMemory, widen_checkpoint
from policy.probe import _probe_key, probe
from swarmcore.evader import EVADER_STRATEGIES, with_evader
from swarmcore.randomization import RandomizationConfig
from swarmcore.scenario import Scenario
from swarmcore.team_loss import TeamDropout
from swarmcore.world import BatchedWorld, Outcome

__all__ = [
    "ESConfig",
    "ESProgress",
    "check_evader_weights",
    "distance_left_m",
    "es_finetune",
    "es_gradient",
]

#: How an episode not captured is scored (``ESConfig.fail_score``).
FailScore = Literal["constant", "distance"]

#: Seed offset of the ``k``-th evader of a mixture (its episodes are not the others').
EVADER_SEED_STRIDE = 100_000


def check_evader_weights(v: dict[str, float]) -> dict[str, float]:
    """An ``[evaders]`` table (scripted strategy -> positive weight), or a ValueError that
    names what is wrong (for ESConfig and policy.distill's DistillConfig)."""
    known = ", ".join(EVADER_STRATEGIES)
    if not v:
        raise ValueError(f"no evader named: give at least one of {known}")
    bad = [k for k in v if k not in EVADER_STRATEGIES]
    if bad:
        raise ValueError(
            f"unknown evader(s) {', '.join(map(repr, bad))}: expected some of {known}"
            + (
                " (the learned evader needs its network: scripts/train_evader.py)"
                if "learned" in bad
                else ""
            )
        )
    for k, w in v.items():
        if not (math.isfinite(w) and w > 0):
            raise ValueError(f"the weight of {k!r} must be a positive number, got {w}")
    return v


class ESConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    init: str = Field(description="checkpoint to start from (its architecture is kept)")
    seed: int = 0
    threads: int = Field(1, ge=1, description="torch CPU threads")
    population: int = Field(32, ge=2, description="perturbed actors per generation (even)")
    episodes: int = Field(64, ge=1, description="deployments each candidate flies")
    sigma: float = Field(0.01, gt=0, description="perturbation scale in parameter units")
    lr: float = Field(0.002, gt=0, description="Adam step size")
    fail_cost_s: float | None = Field(
        None, gt=0, description="score of an episode not captured; None: 1.5 x max_time_s"
    )
    fail_score: FailScore = Field(
        "constant",
        description="an episode not captured scores fail_cost_s (constant) or fail_cost_s "
        "plus the distance it still had to close, over the pursuers' top speed (distance: "
        "failures ranked by how near they came, a gradient where no candidate captures)",
    )
    generations: int | None = Field(None, ge=1)
    budget_minutes: float | None = Field(None, gt=0)
    probe_every: int = Field(5, ge=1, description="generations between greedy probes")
    probe_episodes: int = Field(200, ge=1)
    min_success: float | None = Field(
        0.97, ge=0, le=1, description="best actor: the fastest probe at or above this success"
    )
    shipping_bar: bool = Field(
        False,
        description="a probe can be the best actor only if, against the scenario's own "
        "evader, it loses at most one point of success and one second of capture time to "
        "generation 0's probe (the shipping bar of RESULTS.md, on the probe's seeds)",
    )
    randomization: RandomizationConfig | None = Field(
        None, description="[randomization] of the candidates' episodes and the probes"
    )
    dropout: TeamDropout | None = Field(
        None, description="[dropout]: random pursuers leave the episodes at random times"
    )
    evaders: dict[str, float] | None = Field(
        None,
        description="[evaders]: scripted evader strategy -> weight; each candidate flies "
        "`episodes` episodes against each, its score the weighted mean; None: the "
        "scenario's own evader",
    )
    save_probes: bool = Field(
        False, description="keep every probe's actor as probe-gNNNN.safetensors"
    )
    vel_memory_s: float | None = Field(
        None,
        gt=0,
        description="give the init's observation the evaders' velocity averaged over this "
        "time constant (policy.memory; its inputs start at zero weight, so generation 0 "
        "flies as the init; the widened start is kept as init.safetensors); None: the "
        "init's observation as it is",
    )

    @field_validator("evaders")
    @classmethod
    def _check_evaders(cls, v: dict[str, float] | None) -> dict[str, float] | None:
        return None if v is None else check_evader_weights(v)

    @model_validator(mode="after")
    def _check(self) -> ESConfig:
        if self.generations is None and self.budget_minutes is None:
            raise ValueError("give a budget: generations or budget_minutes")
        if self.population % 2:
            raise ValueError(f"population must be even (antithetic pairs), got {self.population}")
        return self


@dataclass(frozen=True)
class ESProgress:
    wall_s: float
    generation: int
    score_s: float
    success: float
    probe_success: float
    probe_capture_time_s: float
    fraction: float


_CSV_FIELDS = [
    "wall_s",
    "generation",
    "episodes",
    "score_s",
    "success",
    "capture_time_s",
    "step_norm",
    "probe_success",
    "probe_capture_time_s",
]


def fly_candidates(
    flat: FlatActor,
    lp: LearnedPolicy,
    scenario: Scenario,
    flats: torch.Tensor,
    episodes: int,
    seed: int,
    fail_cost_s: float,
    randomization: RandomizationConfig | None = None,
    dropout: TeamDropout | None = None,
    fail_score: FailScore = "constant",
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Fly each of ``flats`` ``(C, D)`` on the same ``episodes`` deployments.

    Returns per candidate: mean score in seconds ``(C,)``, success rate ``(C,)`` and
    mean capture time of the captured episodes ``(C,)`` (NaN if none). An episode not
    captured scores ``fail_cost_s``, plus with ``fail_score="distance"`` its
    :func:`distance_left_m` over the pursuers' top speed.
    """
    if fail_score not in ("constant", "distance"):
        raise ValueError(f"fail_score {fail_score!r}: expected 'constant' or 'distance'")
    c = flats.shape[0]
    world = BatchedWorld(
        scenario,
        c * episodes,
        seed=seed,
        copies=c,
        randomization=randomization,
        team_loss=dropout,
    )
    memory = VelocityMemory(lp.spec)  # every episode's, ended or not (it is cheap)
    with torch.inference_mode():
        prepared = flat.prepare(flats)
        for _ in range(world.max_steps):
            running = world.running
            if not bool(running.any()):
                break
            unit = flat.act(prepared, memory(world.observed_state()), running, lp.spec)
            world.step(unit_to_action(unit, lp.limits, lp.head))
    ok = (world.outcome == int(Outcome.CAPTURED)).view(c, episodes)
    t = world.capture_time_s().view(c, episodes)
    fail = torch.full_like(t, fail_cost_s)
    if fail_score == "distance":
        fail = fail + distance_left_m(world).view(c, episodes) / scenario.pursuer.v_max_m_s
    score = torch.where(ok, t, fail).mean(dim=1)
    # capture_time_s() is NaN for every episode not captured.
    return score, ok.float().mean(dim=1), t.nanmean(dim=1)


def distance_left_m(world: BatchedWorld) -> torch.Tensor:
    """Per episode ``(B,)``, what the capture rule still had to close when it ended: for
    each evader not captured, how far its ``capture.count``-th nearest active pursuer was
    beyond the capture radius, summed over those evaders (0 for a captured episode)."""
    sc = world.scenario
    d = torch.linalg.vector_norm(world.e_pos.unsqueeze(2) - world.p_pos.unsqueeze(1), dim=-1)
    # A pursuer out of the team closes nothing: as far as the arena is wide.
    d = torch.where(world.p_active.unsqueeze(1), d, 2.0 * sc.arena.radius_m)
    k = min(sc.capture.count, d.shape[-1])
    kth = d.topk(k, dim=-1, largest=False).values[..., -1]
    left = (kth - sc.capture.radius_m).clamp_min(0.0)
    return torch.where(world.e_active, left, 0.0).sum(dim=1)


@dataclass(frozen=True)
class _Flight:
    """What every slice of a run shares: the starting checkpoint (its architecture,
    observation layout and action head; the weights flown come with each slice), the
    scenario, the episodes per candidate and the failure cost."""

    key: str
    checkpoint: bytes
    scenario_json: str
    episodes: int
    fail_cost_s: float
    randomization: RandomizationConfig | None = None
    dropout: TeamDropout | None = None
    fail_score: FailScore = "constant"


@dataclass(frozen=True)
class _Slice:
    """Some candidates' parameter vectors ``(k, D)`` and the generation's episode seed."""

    flats: np.ndarray
    seed: int


def _fly_slice(flight: _Flight, part: _Slice) -> tuple[np.ndarray, ...]:
    """One slice of a generation (an executor task): :func:`fly_candidates` on it."""

    def build() -> tuple[FlatActor, LearnedPolicy, Scenario]:
        sc = Scenario.model_validate_json(flight.scenario_json)
        lp = load_policy(flight.checkpoint, sc)
        return FlatActor(lp.actor), lp, sc

    flat, lp, sc = cached(flight.key, build)
    flats = torch.tensor(part.flats)
    out = fly_candidates(
        flat,
        lp,
        sc,
        flats,
        flight.episodes,
        part.seed,
        flight.fail_cost_s,
        flight.randomization,
        flight.dropout,
        flight.fail_score,
    )
    return tuple(t.numpy() for t in out)


def fly_population(
    executor: Executor, flight: _Flight, flats: torch.Tensor, seed: int
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """:func:`fly_candidates` for all of ``flats``, one slice per worker of ``executor``."""
    arr = flats.numpy()
    parts = [_Slice(arr[a:b], seed) for a, b in split(arr.shape[0], executor.workers)]
    done = executor.map(_fly_slice, flight, parts)
    return tuple(  # type: ignore[return-value]
        torch.from_numpy(np.concatenate([d[i] for d in done])) for i in range(3)
    )


def _mixture(
    scenario: Scenario, evaders: dict[str, float] | None
) -> list[tuple[str, float, Scenario]]:
    """``(name, normalised weight, scenario flying it)`` per evader of the mixture (the
    scenario's own evader, weight 1, without one), in the library's order whatever the
    config's (so a checkpoint's recorded config, its keys sorted, reproduces the run)."""
    if evaders is None:
        return [(scenario.evader.strategy, 1.0, scenario)]
    names = [k for k in EVADER_STRATEGIES if k in evaders]
    total = sum(evaders[k] for k in names)
    return [(k, evaders[k] / total, with_evader(scenario, k)) for k in names]


def _within_bar(probe: tuple[float, float], start: tuple[float, float]) -> bool:
    """A probe's ``(success, capture time)`` against the start's: at most one point of
    success and one second of capture time lost (no capture time at the start: the
    success alone; none now where the start had one: outside)."""
    (s, t), (s0, t0) = probe, start
    if s < s0 - 0.01 - 1e-9:
        return False
    if math.isnan(t0):
        return True
    return not math.isnan(t) and t <= t0 + 1.0


def _centred_ranks(x: torch.Tensor) -> torch.Tensor:
    """Ranks of ``x`` scaled to ``[-0.5, 0.5]``; tied values share their mean rank (so a
    population whose scores all tie, none captured for instance, takes no step)."""
    less = (x.unsqueeze(0) < x.unsqueeze(1)).sum(1).to(x.dtype)
    ties = (x.unsqueeze(0) == x.unsqueeze(1)).sum(1).to(x.dtype)
    return (less + 0.5 * (ties - 1)) / max(x.numel() - 1, 1) - 0.5


def es_gradient(
    score_plus: torch.Tensor, score_minus: torch.Tensor, eps: torch.Tensor, sigma: float
) -> torch.Tensor:
    """The ES estimate of the gradient of the score (to be *lowered*) from antithetic pairs:
    ``score_plus[i]`` at ``θ + σ eps[i]``, ``score_minus[i]`` at ``θ - σ eps[i]``, with the
    scores replaced by their centred ranks over the whole population."""
    half = eps.shape[0]
    ranks = _centred_ranks(torch.cat((score_plus, score_minus)))
    return ((ranks[:half] - ranks[half:]).unsqueeze(1) * eps).sum(0) / (2 * half * sigma)


def es_finetune(
    cfg: ESConfig,
    scenario: Scenario,
    out: str | Path,
    *,
    on_progress: Callable[[ESProgress], None] | None = None,
    executor: Executor | None = None,
) -> Path:
    """Fine-tune ``cfg.init``'s actor by ES on ``scenario``; returns the best checkpoint.

    ``executor`` flies each generation's candidates (default: this process); the result
    is the same whichever flies them."""
    torch.set_num_threads(cfg.threads)
    executor = executor or LocalExecutor()
    out = Path(out)
    if (out / "metrics.csv").exists():
        raise TrainingError(f"{out} holds an ES run already: choose another --out")
    out.mkdir(parents=True, exist_ok=True)
    init_bytes = Path(cfg.init).read_bytes()
    if cfg.vel_memory_s is not None:
        start = read_checkpoint(init_bytes, source=str(cfg.init))
        tensors, meta = widen_checkpoint(start, cfg.vel_memory_s)
        init_bytes = write_checkpoint(out / "init.safetensors", tensors, meta).read_bytes()
    lp = LearnedPolicy(read_checkpoint(init_bytes, source=str(cfg.init)), scenario)
    actor = lp.actor
    flat = FlatActor(actor)
    theta0 = flat.vector()
    opt_param = nn.Parameter(theta0.clone())
    opt = torch.optim.Adam([opt_param], lr=cfg.lr)
    gen = torch.Generator().manual_seed(cfg.seed)
    fail_cost = cfg.fail_cost_s or 1.5 * scenario.timing.max_time_s
    half = cfg.population // 2
    best_key: tuple[float, ...] = (-math.inf,)
    t0 = time.monotonic()
    probe_last = (math.nan, math.nan)
    probe_each: dict[str, tuple[float, float]] = {}
    init_meta = lp.meta
    mixture = _mixture(scenario, cfg.evaders)
    own = scenario.evader.strategy
    if cfg.shipping_bar and own not in [name for name, _w, _sc in mixture]:
        raise TrainingError(
            f"shipping_bar compares the probes against the scenario's own evader ({own!r}), "
            "which the [evaders] mixture leaves out: add it to the mixture"
        )
    bar: tuple[float, float] | None = None  # generation 0's own-evader probe
    flights = []
    for _name, w, sc in mixture:
        sc_json = sc.model_dump_json()
        flights.append(
            (
                w,
                _Flight(
                    content_key(init_bytes, sc_json),
                    init_bytes,
                    sc_json,
                    cfg.episodes,
                    fail_cost,
                    cfg.randomization,
                    cfg.dropout,
                    cfg.fail_score,
                ),
            )
        )
    per_gen = (cfg.population + 1) * cfg.episodes * len(mixture)
    fields = list(_CSV_FIELDS)
    if cfg.evaders is not None:
        fields += [
            f"{n}_{k}"
            for n, _w, _sc in mixture
            for k in ("score_s", "success", "probe_success", "probe_capture_time_s")
        ]

    def fraction(g: int) -> float:
        fr = 0.0
        if cfg.generations is not None:
            fr = max(fr, g / cfg.generations)
        if cfg.budget_minutes is not None:
            fr = max(fr, (time.monotonic() - t0) / (60 * cfg.budget_minutes))
        return min(fr, 1.0)

    def save(name: str, vec: torch.Tensor, evaluation: dict[str, Any], g: int) -> None:
        flat.load(vec)
        meta = dict(init_meta)
        meta["training"] = {
            "stage": "es",
            "init": str(cfg.init),
            "init_training": init_meta.get("training", {}),
            "config": cfg.model_dump(),
            "generations": g,
            "episodes": g * per_gen,
            "wall_s": round(time.monotonic() - t0, 1),
        }
        meta["git_commit"] = git_commit()
        meta["evaluation"] = evaluation
        tensors = {f"actor.{k}": v.detach().clone() for k, v in actor.state_dict().items()}
        write_checkpoint(out / name, tensors, meta)

    def do_probe(g: int) -> None:
        nonlocal best_key, probe_last, bar
        flat.load(opt_param.detach())
        for k, (name, _w, sc) in enumerate(mixture):
            probe_each[name] = probe(
                actor,
                sc,
                lp.spec,
                lp.head,
                cfg.probe_episodes,
                seed=10_000_000 + cfg.seed + EVADER_SEED_STRIDE * k,
                device=torch.device("cpu"),
                randomization=cfg.randomization,
                dropout=cfg.dropout,
            )
        # The worst evader's success; the weighted mean of the per-evader capture times.
        sr = min(s for s, _t in probe_each.values())
        ct = sum(w * probe_each[n][1] for n, w, _sc in mixture)
        probe_last = (sr, ct)
        ev: dict[str, Any] = {"probe_success": sr, "probe_capture_time_s": ct}
        ev["probe_episodes"] = cfg.probe_episodes
        if cfg.evaders is not None:
            ev["probe_by_evader"] = {
                n: {"success": s, "capture_time_s": None if math.isnan(t) else t}
                for n, (s, t) in probe_each.items()
            }
            if math.isnan(ct):
                ev["probe_capture_time_s"] = None
        key = _probe_key(sr, ct, cfg.min_success)
        if cfg.shipping_bar:
            if bar is None:
                bar = probe_each[own]
            ev["within_shipping_bar"] = _within_bar(probe_each[own], bar)
            if not ev["within_shipping_bar"]:
                key = (-math.inf,)  # never the best actor
        if cfg.save_probes:
            save(f"probe-g{g:04d}.safetensors", opt_param.detach(), ev, g)
        if key > best_key:
            best_key = key
            save("best.safetensors", opt_param.detach(), ev, g)

    with (out / "metrics.csv").open("w", newline="", encoding="utf-8") as fh:
        writer = csv.DictWriter(fh, fieldnames=fields)
        writer.writeheader()
        do_probe(0)
        g = 0
        while fraction(g) < 1.0:
            g += 1
            centre = opt_param.detach()
            eps = torch.randn(half, centre.numel(), generator=gen)
            flats = torch.cat(
                (centre.unsqueeze(0), centre + cfg.sigma * eps, centre - cfg.sigma * eps)
            )
            seed = cfg.seed * 1_000_003 + g
            each = [
                fly_population(executor, flight, flats, seed + EVADER_SEED_STRIDE * k)
                for k, (_w, flight) in enumerate(flights)
            ]
            weights = torch.tensor([w for w, _f in flights]).unsqueeze(1)
            score, success, ct = (
                (weights * torch.stack([e[i] for e in each])).sum(0) for i in range(3)
            )
            opt.zero_grad(set_to_none=True)
            opt_param.grad = es_gradient(score[1 : 1 + half], score[1 + half :], eps, cfg.sigma)
            opt.step()
            if g % cfg.probe_every == 0:
                do_probe(g)
            row: dict[str, Any] = {
                "wall_s": round(time.monotonic() - t0, 2),
                "generation": g,
                "episodes": g * per_gen,
                "score_s": float(score[0]),
                "success": float(success[0]),
                "capture_time_s": float(ct[0]),
                "step_norm": float((opt_param.detach() - theta0).norm()),
                "probe_success": probe_last[0],
                "probe_capture_time_s": probe_last[1],
            }
            if cfg.evaders is not None:
                for (name, _w, _sc), e in zip(mixture, each, strict=True):
                    row[f"{name}_score_s"] = float(e[0][0])
                    row[f"{name}_success"] = float(e[1][0])
                    row[f"{name}_probe_success"] = probe_each[name][0]
                    row[f"{name}_probe_capture_time_s"] = probe_each[name][1]
            writer.writerow(row)
            fh.flush()
            if on_progress is not None:
                on_progress(
                    ESProgress(
                        wall_s=row["wall_s"],
                        generation=g,
                        score_s=row["score_s"],
                        success=row["success"],
                        probe_success=probe_last[0],
                        probe_capture_time_s=probe_last[1],
                        fraction=fraction(g),
                    )
                )
        if g % cfg.probe_every:
            do_probe(g)
        save(
            "final.safetensors",
            opt_param.detach(),
            {"probe_success": probe_last[0], "probe_capture_time_s": probe_last[1]},
            g,
        )
    best = out / "best.safetensors"
    return best if best.exists() else out / "final.safetensors"
