"""Co-evolution of the learned evader and the pursuers: alternating best responses by ES.

A round trains one side against a *pool* of the other side's past policies (so neither
side forgets what beat it before), by the evolution strategies of ``policy.es``
(antithetic pairs on common random numbers, centred ranks, Adam):

- an *evader round* (:func:`train_evader`) trains the evader network
  (``policy.evader_net``) against a pool of pursuer policies (the rule-based pursuer,
  the shipped BRNN, the pursuers of earlier rounds). The fitness of an episode is the
  evader's survival: 1 when the pursuit fails (an escape or the time limit), else
  ``0.5 * capture_time / max_time`` (caught late is better than caught early); a
  candidate's fitness is its mean over the pool and the episodes;
- a *pursuer round* (:func:`train_pursuer`) fine-tunes a BRNN checkpoint against a
  pool of evaders (the threat evader and the learned evaders so far), with the score of
  ``policy.es`` (capture time, or ``fail_cost_s`` when not captured).

Every candidate of a generation flies the same episodes (``BatchedWorld(copies=...)``),
and the evader network is evaluated for all candidates in one vectorised call per step
(``torch.func.vmap`` over their parameters). ``scripts/train_evader.py`` runs the rounds.
"""

from __future__ import annotations

import copy
import csv
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import nn
from torch.func import functional_call, vmap

from policy.action_head import unit_to_action
from policy.base import Policy
from policy.candidates import FlatActor
from policy.checkpoint import git_commit, write_checkpoint
from policy.es import es_gradient
from policy.evader_net import EvaderMLP, LearnedEvader, evader_meta, save_evader
from policy.learned import LearnedPolicy
from policy.memory import VelocityMemory
from swarmcore.evader import with_evader
from swarmcore.scenario import Scenario
from swarmcore.world import BatchedWorld, Outcome, TeamState

__all__ = ["ESSettings", "Progress", "evader_fitness", "train_evader", "train_pursuer"]

#: Seeds of the probes: disjoint from the generations' (``seed * 1_000_003 + g``) and
#: from the evaluation's (``scripts/learned_evader_results.py``: seed 0 and its chunks).
PROBE_SEED = 20_000_000


@dataclass(frozen=True)
class ESSettings:
    """One round's ES: ``population`` (even) perturbations of scale ``sigma``, each flying
    ``episodes`` episodes against every member of the pool, Adam with ``lr``; it stops
    after ``generations`` or ``budget_minutes``, whichever comes first."""

    population: int = 24
    episodes: int = 24
    sigma: float = 0.05
    lr: float = 0.02
    generations: int | None = None
    budget_minutes: float | None = None
    seed: int = 0
    probe_every: int = 5
    probe_episodes: int = 128

    def __post_init__(self) -> None:
        if self.population < 2 or self.population % 2:
            raise ValueError(f"population must be even and at least 2, got {self.population}")
        if self.generations is None and self.budget_minutes is None:
            raise ValueError("give a budget: generations or budget_minutes")
        for name in ("episodes", "probe_every", "probe_episodes"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be at least 1, got {getattr(self, name)}")
        if not (self.sigma > 0 and self.lr > 0):
            raise ValueError(f"sigma and lr must be positive, got {self.sigma}, {self.lr}")


@dataclass(frozen=True)
class Progress:
    side: str
    generation: int
    wall_s: float
    fitness: float
    probe: dict[str, float]


def evader_fitness(outcome: torch.Tensor, capture_time_s: torch.Tensor, max_time_s: float):
    """Per episode: 1 when not captured, else ``0.5 * capture_time / max_time``."""
    caught = outcome == int(Outcome.CAPTURED)
    late = 0.5 * torch.nan_to_num(capture_time_s, nan=0.0) / max_time_s
    return torch.where(caught, late, torch.ones_like(late))


class _EvaderFlat:
    """The evader MLP's parameters as one vector, and its forward for many vectors."""

    def __init__(self, net: EvaderMLP) -> None:
        self.net = net
        self.names = [n for n, _ in net.named_parameters()]
        self.shapes = [p.shape for _, p in net.named_parameters()]
        self.sizes = [p.numel() for _, p in net.named_parameters()]

    def vector(self) -> torch.Tensor:
        return torch.cat([p.detach().reshape(-1) for p in self.net.parameters()]).clone()

    def load(self, flat: torch.Tensor) -> None:
        with torch.no_grad():
            for p, t in zip(self.net.parameters(), flat.split(self.sizes), strict=True):
                p.copy_(t.view_as(p))

    def batched(self, flats: torch.Tensor, episodes: int) -> Callable[[torch.Tensor], torch.Tensor]:
        """An ``evader_policy`` for a world of ``len(flats) * episodes`` episodes whose
        copy ``c`` flies candidate ``c``."""
        c = flats.shape[0]
        parts = flats.split(self.sizes, dim=-1)
        params = {
            n: t.reshape(c, *s) for n, t, s in zip(self.names, parts, self.shapes, strict=True)
        }
        net = self.net

        def one(p: dict[str, torch.Tensor], obs: torch.Tensor) -> torch.Tensor:
            return functional_call(net, p, (obs,))

        def policy(obs: torch.Tensor) -> torch.Tensor:
            x = obs.to(torch.float32).view(c, episodes, *obs.shape[1:])
            return vmap(one)(params, x).reshape(*obs.shape[:2], -1).to(obs.dtype)

        return policy


def _fly(
    scenario: Scenario,
    pursuer: Callable[[TeamState, torch.Tensor], torch.Tensor],
    evader: Callable[[torch.Tensor], torch.Tensor] | None,
    batch: int,
    seed: int,
    copies: int,
) -> tuple[torch.Tensor, torch.Tensor]:
    world = BatchedWorld(scenario, batch, seed=seed, copies=copies, evader_policy=evader)
    with torch.inference_mode():
        for _ in range(world.max_steps):
            if not bool(world.running.any()):
                break
            world.step(pursuer(world.observed_state(), world.running))
    return world.outcome, world.capture_time_s()


def _acting(p: Policy) -> Callable[[TeamState, torch.Tensor], torch.Tensor]:
    """A pool policy as :func:`_fly`'s pursuer: it acts on every episode."""
    return lambda state, _running: p.act(state)


def _adam(theta: torch.Tensor, lr: float) -> tuple[nn.Parameter, torch.optim.Adam]:
    param = nn.Parameter(theta.clone())
    return param, torch.optim.Adam([param], lr=lr)


def _done(cfg: ESSettings, g: int, t0: float) -> bool:
    if cfg.generations is not None and g >= cfg.generations:
        return True
    return cfg.budget_minutes is not None and time.monotonic() - t0 >= 60 * cfg.budget_minutes


def train_evader(
    scenario: Scenario,
    pool: Sequence[Policy],
    cfg: ESSettings,
    out: str | Path,
    *,
    init: LearnedEvader | None = None,
    hidden: int = 32,
    on_progress: Callable[[Progress], None] | None = None,
    meta_extra: dict[str, Any] | None = None,
) -> Path:
    """An evader round: ES of the evader against ``pool``; returns ``best.safetensors``.

    ``out`` gets ``metrics.csv`` (a row a generation), ``latest.safetensors`` at every
    probe and ``best.safetensors``: the probe with the lowest capture rate over the pool
    (then the latest capture). ``init``: start from this evader (default: a fresh net).
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    sc = with_evader(scenario, "learned")
    if init is not None:
        net = copy.deepcopy(init.net)
    else:
        torch.manual_seed(cfg.seed)  # a fresh network's initial weights
        net = EvaderMLP(hidden)
    flat = _EvaderFlat(net)
    param, opt = _adam(flat.vector(), cfg.lr)
    gen = torch.Generator().manual_seed(cfg.seed)
    half, e = cfg.population // 2, cfg.episodes
    t0 = time.monotonic()
    best: tuple[float, float] = (-math.inf, -math.inf)
    names = [p.name for p in pool]

    def probe() -> dict[str, float]:
        res: dict[str, float] = {}
        policy = flat.batched(param.detach().unsqueeze(0), cfg.probe_episodes)
        for p in pool:
            o, t = _fly(sc, _acting(p), policy, cfg.probe_episodes, PROBE_SEED + cfg.seed, 1)
            ok = o == int(Outcome.CAPTURED)
            res[f"{p.name}_capture"] = float(ok.float().mean())
            res[f"{p.name}_time_s"] = float(t[ok].mean()) if bool(ok.any()) else math.nan
        return res

    def save(name: str, g: int, probe_res: dict[str, float]) -> None:
        flat.load(param.detach())
        training = {
            "stage": "evader-es",
            "pool": names,
            "generations": g,
            "episodes": g * (cfg.population + 1) * e * len(pool),
            "wall_s": round(time.monotonic() - t0, 1),
            "config": {k: getattr(cfg, k) for k in cfg.__dataclass_fields__},
            # JSON has no NaN: a probe with no capture has no capture time (None).
            "evaluation": {
                "probe": {k: None if math.isnan(v) else v for k, v in probe_res.items()},
                "probe_episodes": cfg.probe_episodes,
            },
            **(meta_extra or {}),
        }
        save_evader(out / name, net, evader_meta(sc, net.hidden, training))

    fields = ["generation", "wall_s", "fitness", *[f"{n}_fitness" for n in names]]
    fields += [f"{n}_{k}" for n in names for k in ("capture", "time_s")]
    with (out / "metrics.csv").open("w", newline="", encoding="utf-8") as fh:
        writer = csv.DictWriter(fh, fieldnames=fields)
        writer.writeheader()
        g, probe_res = 0, probe()
        while True:
            if g % cfg.probe_every == 0:
                if g:
                    probe_res = probe()
                save("latest.safetensors", g, probe_res)
                caught = [probe_res[f"{n}_capture"] for n in names]
                times = [probe_res[f"{n}_time_s"] for n in names]
                key = (-sum(caught) / len(caught), sum(0.0 if math.isnan(x) else x for x in times))
                if key > best:
                    best = key
                    save("best.safetensors", g, probe_res)
            if _done(cfg, g, t0):
                break
            g += 1
            centre = param.detach()
            eps = torch.randn(half, centre.numel(), generator=gen)
            flats = torch.cat((centre[None], centre + cfg.sigma * eps, centre - cfg.sigma * eps))
            c = flats.shape[0]
            policy = flat.batched(flats, e)
            fit = torch.zeros(c)
            row: dict[str, Any] = {"generation": g}
            for p in pool:
                o, t = _fly(sc, _acting(p), policy, c * e, cfg.seed * 1_000_003 + g, c)
                f = evader_fitness(o, t, sc.timing.max_time_s).view(c, e).mean(dim=1)
                fit += f / len(pool)
                row[f"{p.name}_fitness"] = round(float(f[0]), 4)
            opt.zero_grad(set_to_none=True)
            # es_gradient lowers its score: the evader's score is minus its fitness.
            param.grad = es_gradient(-fit[1 : 1 + half], -fit[1 + half :], eps, cfg.sigma)
            opt.step()
            row.update(wall_s=round(time.monotonic() - t0, 1), fitness=round(float(fit[0]), 4))
            row.update({k: round(v, 4) for k, v in probe_res.items()})
            writer.writerow(row)
            fh.flush()
            if on_progress is not None:
                on_progress(Progress("evader", g, row["wall_s"], row["fitness"], probe_res))
    return out / "best.safetensors"


def train_pursuer(
    scenario: Scenario,
    init: LearnedPolicy,
    evaders: Sequence[LearnedEvader | None],
    cfg: ESSettings,
    out: str | Path,
    *,
    on_progress: Callable[[Progress], None] | None = None,
) -> Path:
    """A pursuer round: ES fine-tuning of ``init`` (a BRNN) against ``evaders`` (None: the
    scenario's scripted evader); returns ``final.safetensors``."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    actor = copy.deepcopy(init.actor)  # the pool keeps the pursuer it was given
    flat = FlatActor(actor)
    param, opt = _adam(flat.vector(), cfg.lr)
    gen = torch.Generator().manual_seed(cfg.seed)
    half, e = cfg.population // 2, cfg.episodes
    fail_cost = 1.5 * scenario.timing.max_time_s
    t0 = time.monotonic()
    memory = VelocityMemory(init.spec)  # each flight restarts it (its rows start at t 0)
    g = 0
    while not _done(cfg, g, t0):
        g += 1
        centre = param.detach()
        eps = torch.randn(half, centre.numel(), generator=gen)
        flats = torch.cat((centre[None], centre + cfg.sigma * eps, centre - cfg.sigma * eps))
        c = flats.shape[0]

        with torch.inference_mode():
            prepared = flat.prepare(flats)  # once: every step of the generation flies them

        def pursuer(
            state: TeamState, running: torch.Tensor, prepared: Any = prepared
        ) -> torch.Tensor:
            unit = flat.act(prepared, memory(state), running, init.spec)  # running rows only
            return unit_to_action(unit, init.limits, init.head)

        score = torch.zeros(c)
        for ev in evaders:
            sc = scenario if ev is None else with_evader(scenario, "learned")
            o, t = _fly(sc, pursuer, ev, c * e, cfg.seed * 1_000_003 + g, c)
            ok = o == int(Outcome.CAPTURED)
            s = torch.where(ok, torch.nan_to_num(t, nan=0.0), torch.full_like(t, fail_cost))
            score += s.view(c, e).mean(dim=1) / len(evaders)
        opt.zero_grad(set_to_none=True)
        param.grad = es_gradient(score[1 : 1 + half], score[1 + half :], eps, cfg.sigma)
        opt.step()
        if on_progress is not None:
            wall = round(time.monotonic() - t0, 1)
            on_progress(Progress("pursuer", g, wall, float(score[0]), {}))
    flat.load(param.detach())
    meta = dict(init.meta)
    meta["training"] = {
        "stage": "coevolution-pursuer-es",
        "init_training": init.meta.get("training", {}),
        "evaders": [ev.name if ev is not None else scenario.evader.strategy for ev in evaders],
        "generations": g,
        "wall_s": round(time.monotonic() - t0, 1),
    }
    meta["git_commit"] = git_commit()
    tensors = {f"actor.{k}": v.detach().clone() for k, v in actor.state_dict().items()}
    return write_checkpoint(out / "final.safetensors", tensors, meta)
