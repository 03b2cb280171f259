"""Distillation from privileged teachers by DAgger (issue 12): one actor that flies as
each evader's best teacher, having to tell the evaders apart from what it observes.

ES against a mixture of evaders (``policy.es``, ``[evaders]``) traded the threat evader's
capture time for zigzag captures and stalled at about 88 % of its 5v2 probes against the
zigzag evader, while a scripted pursuer that reads the course captures 93.5 %
(``policy.course``). Here each evader of the mixture has a *teacher* that knows which
evader it faces (privileged, as in "learning by cheating", Chen et al. 2019): ``init``
(the starting checkpoint itself, frozen: the student must not forget what it does well)
or any policy spec (``course``, ``intercept``, a checkpoint path). The student starts as
the init and learns by DAgger (Ross et al., 2011):

1. every round, the student flies ``envs`` fresh episodes against each evader, with
   Gaussian noise ``noise`` on its unit actions (``[randomization]``: on randomised
   dynamics, the probes too, as in ES); that evader's teacher labels every
   ``sample_every``-th step of every running episode (what it would command there);
2. the student regresses on the labels of the last ``keep_rounds`` rounds (the mean
   squared error of the unit actions over active pursuers, each evader's loss weighted by
   ``[evaders]``), ``updates`` Adam steps of ``batch_size`` samples per evader;
3. every ``probe_every`` rounds, greedy probes on fresh episodes per evader (the ES
   probes' seeds); the best probe, ranked as ES ranks them (the worst evader's success,
   then the weighted capture time) and, with ``shipping_bar``, only within one point and
   one second of round 0 against the scenario's own evader, is ``best.safetensors``.

The observation is the init's (its velocity memory included: that is what can tell a
zigzag from a threat evader), so the result flies wherever the init did; its metadata is
the init's with a ``distill`` training stage (this config, the init's sha256, the round).
"""

from __future__ import annotations

import copy
import csv
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator
from torch import nn

from policy.action_head import action_to_unit, unit_to_action
from policy.checkpoint import git_commit, read_checkpoint, write_checkpoint
from policy.errors import TrainingError
from policy.es import EVADER_SEED_STRIDE, _mixture, _within_bar, check_evader_weights
from policy.learned import LearnedPolicy
from policy.memory import VelocityMemory
from policy.obs import build_observations
from policy.probe import _probe_key, probe
from policy.registry import resolve_policy
from swarmcore.evader import with_evader
from swarmcore.randomization import RandomizationConfig
from swarmcore.scenario import Scenario
from swarmcore.world import BatchedWorld, Outcome, limits_of

__all__ = [
    "DEFAULT_TEACHERS",
    "INIT_TEACHER",
    "DistillConfig",
    "DistillProgress",
    "check_teachers",
    "distill",
]

#: The teacher that is the starting checkpoint itself, frozen.
INIT_TEACHER = "init"
#: The teacher of an evader that ``[teachers]`` leaves out.
DEFAULT_TEACHERS = {"threat": INIT_TEACHER, "zigzag": "course"}


class DistillConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    init: str = Field(description="checkpoint to start from (the student; its observation)")
    seed: int = 0
    threads: int = Field(1, ge=1, description="torch CPU threads")
    rounds: int = Field(24, ge=1, description="DAgger rounds")
    envs: int = Field(32, ge=1, description="episodes flown against each evader per round")
    sample_every: int = Field(2, ge=1, description="label every this many steps")
    keep_rounds: int = Field(6, ge=1, description="rounds of labels the student learns from")
    updates: int = Field(400, ge=1, description="Adam steps per round")
    batch_size: int = Field(512, ge=1, description="samples per evader per step")
    lr: float = Field(1e-4, gt=0, description="Adam step size")
    grad_clip: float = Field(1.0, gt=0, description="gradient norm clip")
    noise: float = Field(0.05, ge=0, description="the flying student's noise (unit actions)")
    probe_every: int = Field(2, ge=1, description="rounds between greedy probes")
    probe_episodes: int = Field(100, ge=1, description="episodes per evader per probe")
    min_success: float | None = Field(
        0.97, ge=0, le=1, description="best actor: the fastest probe at or above this success"
    )
    save_probes: bool = Field(
        False, description="keep every probe's actor as probe-rNNN.safetensors"
    )
    shipping_bar: bool = Field(
        True,
        description="a probe can be the best actor only within one point of success and "
        "one second of capture time of round 0's, against the scenario's own evader",
    )
    randomization: RandomizationConfig | None = Field(
        None, description="[randomization] of the rounds' episodes and the probes (as ES's)"
    )
    evaders: dict[str, float] = Field(
        default_factory=lambda: {"threat": 1.0, "zigzag": 1.0},
        description="[evaders]: scripted evader -> weight of its loss",
    )
    teachers: dict[str, str] = Field(
        default_factory=dict,
        description="[teachers]: evader -> teacher: init (the starting checkpoint, frozen) "
        "or a policy spec (heuristic, intercept, course, brnn, maddpg, a checkpoint path); "
        "an evader flown without one: DEFAULT_TEACHERS's, where it has one",
    )

    @model_validator(mode="before")
    @classmethod
    def _default_teachers(cls, data: Any) -> Any:
        if isinstance(data, dict):
            evaders = data.get("evaders") or {"threat": 1.0, "zigzag": 1.0}
            given = data.get("teachers") or {}
            if isinstance(evaders, dict) and isinstance(given, dict):
                fill = {k: t for k, t in DEFAULT_TEACHERS.items() if k in evaders}
                data = {**data, "teachers": {**fill, **given}}
        return data

    @field_validator("evaders")
    @classmethod
    def _check_evaders(cls, v: dict[str, float]) -> dict[str, float]:
        return check_evader_weights(v)

    @model_validator(mode="after")
    def _check(self) -> DistillConfig:
        missing = [k for k in self.evaders if k not in self.teachers]
        if missing:
            raise ValueError(f"no teacher for evader(s) {', '.join(missing)}: add [teachers]")
        extra = [k for k in self.teachers if k not in self.evaders]
        if extra:
            raise ValueError(
                f"teacher(s) for {', '.join(extra)}, which [evaders] does not fly: "
                "give each a weight or remove it"
            )
        for k, t in self.teachers.items():
            if not t.strip():
                raise ValueError(f"the teacher of {k!r} is empty: init or a policy spec")
        return self


@dataclass(frozen=True)
class DistillProgress:
    wall_s: float
    round: int
    rounds: int
    loss: float
    #: evader -> (success, mean capture time) of the last probe
    probe: dict[str, tuple[float, float]]


def check_teachers(cfg: DistillConfig, scenario: Scenario) -> None:
    """Resolve every teacher of ``cfg`` for ``scenario`` (a bad spec fails before any work)."""
    for k, spec in cfg.teachers.items():
        if spec != INIT_TEACHER:
            try:
                resolve_policy(spec, with_evader(scenario, k))
            except ValueError as exc:  # PolicySpecError
                raise TrainingError(f"[teachers] {k} = {spec!r}: {exc}") from exc


def distill(
    cfg: DistillConfig,
    scenario: Scenario,
    out: str | Path,
    *,
    on_progress: Callable[[DistillProgress], None] | None = None,
) -> Path:
    """Distil ``cfg.teachers`` into ``cfg.init``'s actor on ``scenario``; returns the best
    checkpoint (``final.safetensors`` when no probe qualified)."""
    torch.set_num_threads(cfg.threads)
    out = Path(out)
    if (out / "metrics.csv").exists():
        raise TrainingError(f"{out} holds a distillation run already: choose another --out")
    init_bytes = Path(cfg.init).read_bytes()
    init = LearnedPolicy(read_checkpoint(init_bytes, source=str(cfg.init)), scenario)
    mixture = _mixture(scenario, cfg.evaders)
    names = [k for k, _w, _sc in mixture]
    own = scenario.evader.strategy
    if cfg.shipping_bar and own not in names:
        raise TrainingError(
            f"shipping_bar compares the probes against the scenario's own evader ({own!r}), "
            "which [evaders] leaves out: add it"
        )
    scenarios = {k: sc for k, _w, sc in mixture}
    check_teachers(cfg, scenario)
    out.mkdir(parents=True, exist_ok=True)
    spec, head, limits = init.spec, init.head, limits_of(scenario.pursuer)
    frozen = init.actor
    student = copy.deepcopy(frozen).train().requires_grad_(True)
    opt = torch.optim.Adam(student.parameters(), lr=cfg.lr)
    gen = torch.Generator().manual_seed(cfg.seed)
    weights = {k: w for k, w, _sc in mixture}
    data: dict[str, list[tuple[torch.Tensor, ...]]] = {k: [] for k in names}
    t0 = time.monotonic()

    def rollout(k: str, seed: int) -> tuple[tuple[torch.Tensor, ...], float]:
        """(observations, teacher's unit actions, active-pursuer mask) of one round, and
        the noisy student's success in it."""
        sc = scenarios[k]
        world = BatchedWorld(sc, cfg.envs, seed=seed, randomization=cfg.randomization)
        memory = VelocityMemory(spec)
        teacher = None if cfg.teachers[k] == INIT_TEACHER else resolve_policy(cfg.teachers[k], sc)
        obs_l, tgt_l, mask_l = [], [], []
        student.eval()
        with torch.inference_mode():
            for step in range(world.max_steps):
                if not bool(world.running.any()):
                    break
                state = world.observed_state()
                obs = build_observations(memory(state), spec).to(torch.float32)
                unit = student(obs)
                if step % cfg.sample_every == 0:
                    if teacher is None:
                        target = frozen(obs)
                    else:
                        act = teacher.act(state).to(torch.float32)
                        target = action_to_unit(act, limits, head).clamp(-1.0, 1.0)
                    run = world.running
                    obs_l.append(obs[run])
                    tgt_l.append(target[run])
                    mask_l.append(state.p_active[run].float())
                noise = cfg.noise * torch.randn(unit.shape, generator=gen)
                unit = (unit + noise).clamp(-1.0, 1.0)
                world.step(unit_to_action(unit, limits, head).to(state.p_pos.dtype))
        success = float((world.outcome == int(Outcome.CAPTURED)).float().mean())
        return (torch.cat(obs_l), torch.cat(tgt_l), torch.cat(mask_l)), success

    best_key: tuple[float, ...] = (-math.inf,)
    bar: tuple[float, float] | None = None
    last_probe: dict[str, tuple[float, float]] = {}

    def save(name: str, rnd: int, evaluation: dict[str, Any]) -> None:
        meta = dict(init.meta)
        meta["training"] = {
            "stage": "distill",
            "init": str(cfg.init),
            "init_sha256": init.sha256,
            "init_training": init.meta.get("training", {}),
            "config": cfg.model_dump(),
            "rounds": rnd,
            "wall_s": round(time.monotonic() - t0, 1),
        }
        meta["git_commit"] = git_commit()
        meta["evaluation"] = evaluation
        tensors = {f"actor.{k}": v.detach().clone() for k, v in student.state_dict().items()}
        write_checkpoint(out / name, tensors, meta)

    def do_probe(rnd: int) -> dict[str, Any]:
        nonlocal best_key, bar
        student.eval()
        for i, k in enumerate(names):
            last_probe[k] = probe(
                student,
                scenarios[k],
                spec,
                head,
                cfg.probe_episodes,
                seed=10_000_000 + cfg.seed + EVADER_SEED_STRIDE * i,
                device=torch.device("cpu"),
                randomization=cfg.randomization,
            )
        sr = min(s for s, _t in last_probe.values())
        ct = sum(weights[k] * last_probe[k][1] for k in names)
        ev: dict[str, Any] = {
            "probe_success": sr,
            "probe_capture_time_s": None if math.isnan(ct) else ct,
            "probe_episodes": cfg.probe_episodes,
            "probe_by_evader": {
                k: {"success": s, "capture_time_s": None if math.isnan(t) else t}
                for k, (s, t) in last_probe.items()
            },
        }
        key = _probe_key(sr, ct, cfg.min_success)
        if cfg.shipping_bar:
            if bar is None:
                bar = last_probe[own]
            ev["within_shipping_bar"] = _within_bar(last_probe[own], bar)
            if not ev["within_shipping_bar"]:
                key = (-math.inf,)
        if cfg.save_probes:
            save(f"probe-r{rnd:03d}.safetensors", rnd, ev)
        if key > best_key:
            best_key = key
            save("best.safetensors", rnd, ev)
        return ev

    fields = ["wall_s", "round", "samples", "loss"]
    fields += [f"{k}_{f}" for k in names for f in ("loss", "success", "probe_success")]
    fields += [f"{k}_probe_capture_time_s" for k in names] + ["within_shipping_bar"]
    with (out / "metrics.csv").open("w", newline="", encoding="utf-8") as fh:
        writer = csv.DictWriter(fh, fieldnames=fields)
        writer.writeheader()
        ev = do_probe(0)
        for rnd in range(1, cfg.rounds + 1):
            row: dict[str, Any] = {"round": rnd}
            for i, k in enumerate(names):
                seed = cfg.seed * 1_000_003 + rnd + EVADER_SEED_STRIDE * i
                labels, row[f"{k}_success"] = rollout(k, seed)
                data[k] = (data[k] + [labels])[-cfg.keep_rounds :]
            pools = {k: [torch.cat(parts) for parts in zip(*data[k], strict=True)] for k in names}
            row["samples"] = sum(int(p[0].shape[0]) for p in pools.values())
            student.train()
            sums = dict.fromkeys(names, 0.0)
            for _ in range(cfg.updates):
                loss = torch.zeros(())
                for k in names:
                    obs, tgt, mask = pools[k]
                    idx = torch.randint(0, obs.shape[0], (cfg.batch_size,), generator=gen)
                    err = ((student(obs[idx]) - tgt[idx]) ** 2).sum(-1)
                    lk = (err * mask[idx]).sum() / mask[idx].sum().clamp_min(1.0)
                    sums[k] += float(lk.detach())
                    loss = loss + weights[k] * lk
                opt.zero_grad(set_to_none=True)
                loss.backward()
                nn.utils.clip_grad_norm_(student.parameters(), cfg.grad_clip)
                opt.step()
            row["loss"] = sum(weights[k] * sums[k] for k in names) / cfg.updates
            for k in names:
                row[f"{k}_loss"] = sums[k] / cfg.updates
            if rnd % cfg.probe_every == 0 or rnd == cfg.rounds:
                ev = do_probe(rnd)
                row["within_shipping_bar"] = ev.get("within_shipping_bar")
            for k in names:
                row[f"{k}_probe_success"] = last_probe[k][0]
                row[f"{k}_probe_capture_time_s"] = last_probe[k][1]
            row["wall_s"] = round(time.monotonic() - t0, 1)
            writer.writerow(row)
            fh.flush()
            if on_progress is not None:
                on_progress(
                    DistillProgress(row["wall_s"], rnd, cfg.rounds, row["loss"], dict(last_probe))
                )
        save("final.safetensors", cfg.rounds, ev)
    best = out / "best.safetensors"
    return best if best.exists() else out / "final.safetensors"
