"""The training loop shared by BRNN and MADDPG: config, phases, metrics, checkpoints.

Reads top to bottom (CleanRL style):

1. demonstrations: ``bc_env_steps`` steps of every env flown by ``demo_policy`` (the
   rule-based pursuer by default) with a little noise; the transitions fill the replay
   buffer and the (observation, demonstrated action) pairs train the actor by
   behaviour cloning for ``bc_updates`` steps. A decision: DDPG from scratch needs far
   more than the minutes this 2-core machine gives a run; starting from the baseline's
   behaviour and improving on it with the DDPG objective is what the budget allows.
   Both algorithms get the same phase, so the comparison stays fair. With
   ``dagger_rounds`` the clone then flies ``dagger_env_steps`` steps per round, the
   demonstrator labels the states it visits and the actor is cloned again on every label
   so far (DAgger), with a probe after each round;
2. critic warm-up: ``critic_warmup_updates`` critic-only updates on that data, so the
   first actor gradients come from a critic that has seen something;
3. DDPG: every env step adds ``n_envs`` transitions (``n_step``-step returns when
   ``n_step > 1``, demonstrations included) and runs ``updates_per_step`` updates;
   exploration noise decays linearly from ``noise_start`` to ``noise_end``, the anchor
   to the cloned actor from ``anchor_weight`` to ``anchor_weight_end``; the actor is
   updated every ``policy_delay`` critic updates (TD3).

A greedy probe (no noise, fresh seeded episodes) runs every ``probe_every_s``; the
best probed actor is ``best.safetensors`` (``probe_min_success`` picks the fastest
probe above a success rate instead of the most successful one). Metrics go to
``metrics.csv`` and, when the ``tensorboard`` package is installed, the same scalars to
TensorBoard event files in ``tensorboard/``; the full training state (networks,
targets, optimisers, counters) to ``resume.safetensors``.
Resuming restores networks, optimisers and schedules; the replay buffer and the
episodes in flight start afresh (they are too large to checkpoint).
"""

from __future__ import annotations

import csv
import math
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import torch
from pydantic import BaseModel, ConfigDict, Field, model_validator

from policy.action_head import ActionHead, action_to_unit
from policy.checkpoint import git_commit, read_checkpoint, write_checkpoint
from policy.ddpg import DDPGLearner, make_networks
from policy.env import PursuitEnv, Transition
from policy.errors import CheckpointError, TrainingError
from policy.learned import action_meta
from policy.probe import _probe_key, probe
from policy.replay import NStep, ReplayBuffer
from policy.reward import RewardConfig
from swarmcore.randomization import RandomizationConfig
from swarmcore.scenario import Scenario
from swarmcore.team_loss import TeamDropout
from swarmcore.world import limits_of

__all__ = ["Progress", "TrainConfig", "train"]


class TrainConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    scenario: str = Field(description="built-in scenario name or TOML path")
    algo: Literal["brnn", "maddpg"]
    seed: int = 0
    device: str = "cpu"
    threads: int = Field(1, ge=1, description="torch CPU threads")
    n_envs: int = Field(128, ge=1, description="episodes stepped together")
    hidden: int = Field(64, ge=4)
    head: ActionHead = "thrust"
    lr_actor: float = Field(1e-3, gt=0)
    lr_critic: float = Field(1e-3, gt=0)
    gamma: float = Field(0.95, gt=0, le=1)
    n_step: int = Field(
        1, ge=1, le=200, description="env steps per TD target (n-step returns); 1: one-step"
    )
    tau: float = Field(0.01, gt=0, le=1, description="soft update coefficient κ")
    batch_size: int = Field(256, ge=1)
    buffer_size: int = Field(400_000, ge=1)
    updates_per_step: int = Field(1, ge=0)
    grad_clip: float = Field(1.0, gt=0)
    noise_start: float = Field(0.2, ge=0)
    noise_end: float = Field(0.03, ge=0)
    noise_decay_steps: int = Field(4000, ge=1, description="env steps of the linear decay")
    demo_policy: str | None = Field("heuristic", description="policy spec to clone; None: none")
    demo_noise: float = Field(0.1, ge=0)
    bc_env_steps: int = Field(600, ge=0)
    bc_updates: int = Field(1500, ge=0)
    dagger_rounds: int = Field(
        0,
        ge=0,
        description="DAgger rounds after cloning: the cloned actor flies, the demonstrator "
        "labels the states it visits, the actor is cloned on all labels so far",
    )
    dagger_env_steps: int = Field(600, ge=1, description="env steps flown per DAgger round")
    dagger_updates: int = Field(1500, ge=0, description="cloning updates per DAgger round")
    dagger_noise: float = Field(0.05, ge=0, description="exploration noise of the flying actor")
    critic_warmup_updates: int = Field(500, ge=0)
    anchor_weight: float = Field(0.2, ge=0, description="weight of the anchor at the start")
    anchor_weight_end: float = Field(0.2, ge=0, description="... after anchor_decay_steps")
    anchor_decay_steps: int = Field(4000, ge=1)
    q_weight: float = Field(2.5, ge=0, description="weight of the normalised Q in the actor loss")
    policy_delay: int = Field(2, ge=1, description="critic updates per actor update (TD3)")
    budget_minutes: float | None = Field(None, gt=0)
    episodes: int | None = Field(None, ge=1)
    probe_every_s: float = Field(60.0, gt=0)
    probe_episodes: int = Field(200, ge=1)
    probe_min_success: float | None = Field(
        None,
        ge=0,
        le=1,
        description="best actor: the fastest probe at or above this success rate "
        "(a probe below it ranks after every probe at or above it); None: the highest "
        "success rate, then the fastest",
    )
    checkpoint_every_s: float = Field(120.0, gt=0)
    reward: RewardConfig = RewardConfig()
    randomization: RandomizationConfig | None = Field(
        None,
        description="[randomization]: per-episode dynamics, latency, observation noise and "
        "stale telemetry of the training episodes and probes; None: the frozen world",
    )
    dropout: TeamDropout | None = Field(
        None,
        description="[dropout]: random pursuers leave training episodes at random times",
    )

    @model_validator(mode="after")
    def _budget(self) -> TrainConfig:
        if self.budget_minutes is None and self.episodes is None:
            raise ValueError("give a budget: budget_minutes or episodes")
        return self


@dataclass(frozen=True)
class Progress:
    wall_s: float
    phase: str
    env_steps: int
    episodes: int
    updates: int
    success_ma: float
    return_ma: float
    probe_success: float
    fraction: float


_CSV_FIELDS = [
    "wall_s",
    "phase",
    "env_steps",
    "episodes",
    "updates",
    "noise",
    "success_ma",
    "return_ma",
    "capture_time_ma_s",
    "critic_loss",
    "actor_q",
    "anchor_loss",
    "probe_success",
    "probe_capture_time_s",
]


#: metrics.csv columns that are no TensorBoard scalar (the step axis, a label).
_TB_SKIP = frozenset({"env_steps", "phase"})


def _tensorboard_writer(path: Path) -> Any:
    """A ``SummaryWriter`` on ``path`` when the ``tensorboard`` package is installed
    (the optional extra ``swarmctl[tensorboard]``), else ``None``: the same scalars as
    metrics.csv, one event per CSV row, against env steps."""
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:
        return None
    return SummaryWriter(log_dir=str(path))


def _opt_tensors(prefix: str, opt: torch.optim.Optimizer) -> tuple[dict[str, torch.Tensor], Any]:
    sd = opt.state_dict()
    out: dict[str, torch.Tensor] = {}
    for idx, st in sd["state"].items():
        for k, v in st.items():
            out[f"{prefix}.{idx}.{k}"] = torch.as_tensor(v, dtype=torch.float32)
    return out, sd["param_groups"]


def _load_opt(opt: torch.optim.Optimizer, tensors: dict[str, torch.Tensor], groups: Any) -> None:
    state: dict[int, dict[str, torch.Tensor]] = {}
    for key, v in tensors.items():
        idx, k = key.split(".", 1)
        state.setdefault(int(idx), {})[k] = v
    opt.load_state_dict({"state": state, "param_groups": groups})


class _Run:
    """State of one training run (kept in one object so checkpoints see all of it)."""

    def __init__(self, cfg: TrainConfig, scenario: Scenario, out: Path) -> None:
        self.cfg, self.scenario, self.out = cfg, scenario, out
        self.device = torch.device(cfg.device)
        torch.manual_seed(cfg.seed)
        self.env = PursuitEnv(
            scenario,
            cfg.n_envs,
            seed=cfg.seed,
            reward=cfg.reward,
            head=cfg.head,
            device=self.device,
            randomization=cfg.randomization,
            team_loss=cfg.dropout,
        )
        self.spec = self.env.spec
        n_p, n_f = scenario.n_pursuers, self.spec.n_features
        actor, critic = make_networks(cfg.algo, n_p, n_f, cfg.hidden)
        self.learner = DDPGLearner(
            actor.to(self.device),
            critic.to(self.device),
            lr_actor=cfg.lr_actor,
            lr_critic=cfg.lr_critic,
            gamma=cfg.gamma,
            tau=cfg.tau,
            grad_clip=cfg.grad_clip,
        )
        self.buffer = ReplayBuffer(cfg.buffer_size, n_p, n_f, seed=cfg.seed + 1, device=self.device)
        self.noise_gen = torch.Generator(device=self.device)
        self.noise_gen.manual_seed(cfg.seed + 2)
        self.env_steps = self.updates = self.episodes = 0
        self.elapsed_s = 0.0
        self.phase = "demo"
        self.best: tuple[float, float] = (-1.0, math.inf)
        self.probe_last: tuple[float, float] = (math.nan, math.nan)

    # ------------------------------------------------------------------ metadata
    def meta(self, evaluation: dict[str, Any] | None = None) -> dict[str, Any]:
        sc = self.scenario
        return {
            "algo": self.cfg.algo,
            "architecture": {"n_features": self.spec.n_features, "hidden": self.cfg.hidden},
            "observation": self.spec.to_meta(),
            "action": action_meta(sc, self.cfg.head),
            "teams": {"pursuers": sc.n_pursuers, "evaders": sc.n_evaders},
            "scenario": {"name": sc.name, "version": sc.version, "dt_s": sc.timing.dt_s},
            "training": {
                "config": self.cfg.model_dump(),
                "env_steps": self.env_steps,
                "episodes": self.episodes,
                "updates": self.updates,
                "wall_s": round(self.elapsed_s, 1),
            },
            "git_commit": git_commit(),
            "evaluation": evaluation or {},
        }

    def save_actor(self, name: str, evaluation: dict[str, Any] | None = None) -> Path:
        tensors = {f"actor.{k}": v for k, v in self.learner.actor.state_dict().items()}
        return write_checkpoint(self.out / name, tensors, self.meta(evaluation))

    def save_resume(self) -> None:
        tensors: dict[str, torch.Tensor] = {}
        for name, mod in self.learner.state_dicts().items():
            tensors.update({f"{name}.{k}": v for k, v in mod.state_dict().items()})
        a_t, a_g = _opt_tensors("actor_opt", self.learner.actor_opt)
        c_t, c_g = _opt_tensors("critic_opt", self.learner.critic_opt)
        tensors.update(a_t)
        tensors.update(c_t)
        meta = self.meta()
        meta["resume"] = {
            "env_steps": self.env_steps,
            "updates": self.updates,
            "episodes": self.episodes,
            "elapsed_s": self.elapsed_s,
            "phase": self.phase,
            "best": list(self.best),
            "actor_opt_groups": a_g,
            "critic_opt_groups": c_g,
        }
        write_checkpoint(self.out / "resume.safetensors", tensors, meta)

    def load_resume(self) -> None:
        path = self.out / "resume.safetensors"
        if not path.exists():
            raise TrainingError(f"--resume: no {path}")
        try:
            ck = read_checkpoint(path)
        except CheckpointError as exc:
            raise TrainingError(f"--resume: {exc}") from exc
        old = ck.meta["training"].get("config", {})
        for key in ("scenario", "algo", "hidden", "head"):
            if old.get(key) != getattr(self.cfg, key):
                raise TrainingError(f"--resume: the run in {self.out} has {key}={old.get(key)!r}")
        r = ck.meta["resume"]
        lr = self.learner
        try:
            for name in ("actor", "critic", "actor_target", "critic_target"):
                getattr(lr, name).load_state_dict(ck.group(name))
            if ck.group("anchor"):
                lr.anchor = make_networks(
                    self.cfg.algo, self.scenario.n_pursuers, self.spec.n_features, self.cfg.hidden
                )[0].to(self.device)
                lr.anchor.load_state_dict(ck.group("anchor"))
                lr.anchor.requires_grad_(False)
            _load_opt(lr.actor_opt, ck.group("actor_opt"), r["actor_opt_groups"])
            _load_opt(lr.critic_opt, ck.group("critic_opt"), r["critic_opt_groups"])
        except (RuntimeError, KeyError, ValueError) as exc:
            raise TrainingError(f"--resume: {path} does not fit this run ({exc})") from exc
        self.env_steps, self.updates = int(r["env_steps"]), int(r["updates"])
        self.episodes, self.elapsed_s = int(r["episodes"]), float(r["elapsed_s"])
        self.phase, self.best = str(r["phase"]), (float(r["best"][0]), float(r["best"][1]))
        # New episodes for the resumed run: a seed that differs from the first run's.
        self.env = PursuitEnv(
            self.scenario,
            self.cfg.n_envs,
            seed=self.cfg.seed + 1000 + self.env_steps,
            reward=self.cfg.reward,
            head=self.cfg.head,
            device=self.device,
            randomization=self.cfg.randomization,
            team_loss=self.cfg.dropout,
        )


def train(
    cfg: TrainConfig,
    scenario: Scenario,
    out: str | Path,
    *,
    resume: bool = False,
    on_progress: Callable[[Progress], None] | None = None,
) -> Path:
    """Run one training; returns the path of the best actor checkpoint."""
    torch.set_num_threads(cfg.threads)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    run = _Run(cfg, scenario, out)
    if resume:
        run.load_resume()
    elif (out / "resume.safetensors").exists():
        raise TrainingError(f"{out} holds a run already: pass --resume or choose another --out")
    lr, env, buf = run.learner, run.env, run.buffer
    nstep = NStep(cfg.n_step, cfg.gamma)

    def store(tr: Transition) -> None:
        out_tr = nstep.push(tr)
        if out_tr is not None:
            buf.add(out_tr)

    limits = limits_of(scenario.pursuer)
    t0 = time.monotonic() - run.elapsed_s
    win_success: deque[float] = deque(maxlen=200)
    win_return: deque[float] = deque(maxlen=200)
    win_ct: deque[float] = deque(maxlen=200)
    losses: dict[str, float] = {
        "critic_loss": math.nan,
        "actor_q": math.nan,
        "anchor_loss": math.nan,
    }
    csv_path = out / "metrics.csv"
    new_csv = not csv_path.exists() or not resume
    csv_file = csv_path.open("w" if new_csv else "a", newline="", encoding="utf-8")
    writer = csv.DictWriter(csv_file, fieldnames=_CSV_FIELDS)
    if new_csv:
        writer.writeheader()
    tb = _tensorboard_writer(out / "tensorboard")
    last_probe = last_ckpt = last_log = time.monotonic()

    def budget_fraction() -> float:
        fr = 0.0
        if cfg.budget_minutes is not None:
            fr = max(fr, (time.monotonic() - t0) / (60 * cfg.budget_minutes))
        if cfg.episodes is not None:
            fr = max(fr, run.episodes / cfg.episodes)
        return min(fr, 1.0)

    def harvest() -> None:
        st = env.stats.drain()
        run.episodes += len(st.success)
        win_success.extend(float(s) for s in st.success)
        win_return.extend(st.returns)
        win_ct.extend(st.capture_time_s)

    def noise_sigma() -> float:
        k = min(run.env_steps / cfg.noise_decay_steps, 1.0)
        return cfg.noise_start + k * (cfg.noise_end - cfg.noise_start)

    def log(force: bool = False) -> None:
        nonlocal last_log
        now = time.monotonic()
        if not force and now - last_log < 2.0:
            return
        last_log = now
        run.elapsed_s = now - t0
        row: dict[str, Any] = {
            "wall_s": round(run.elapsed_s, 2),
            "phase": run.phase,
            "env_steps": run.env_steps,
            "episodes": run.episodes,
            "updates": run.updates,
            "noise": round(noise_sigma(), 4),
            "success_ma": _mean(win_success),
            "return_ma": _mean(win_return),
            "capture_time_ma_s": _mean(win_ct),
            **losses,
            "probe_success": run.probe_last[0],
            "probe_capture_time_s": run.probe_last[1],
        }
        writer.writerow(row)
        csv_file.flush()
        if tb is not None:
            for key, value in row.items():
                if key not in _TB_SKIP and not math.isnan(float(value)):
                    tb.add_scalar(f"train/{key}", value, global_step=run.env_steps)
        if on_progress is not None:
            on_progress(
                Progress(
                    wall_s=run.elapsed_s,
                    phase=run.phase,
                    env_steps=run.env_steps,
                    episodes=run.episodes,
                    updates=run.updates,
                    success_ma=_mean(win_success),
                    return_ma=_mean(win_return),
                    probe_success=run.probe_last[0],
                    fraction=budget_fraction(),
                )
            )

    def do_probe() -> None:
        sr, ct = probe(
            lr.actor,
            scenario,
            run.spec,
            cfg.head,
            cfg.probe_episodes,
            seed=10_000_000 + cfg.seed,
            device=run.device,
            randomization=cfg.randomization,
            dropout=cfg.dropout,
        )
        run.probe_last = (sr, ct)
        if _probe_key(sr, ct, cfg.probe_min_success) > _probe_key(*run.best, cfg.probe_min_success):
            run.best = (sr, ct)
            run.save_actor(
                "best.safetensors",
                {
                    "probe_success": sr,
                    "probe_capture_time_s": ct,
                    "probe_episodes": cfg.probe_episodes,
                },
            )

    try:
        # 1. Demonstrations and behaviour cloning.
        if run.phase == "demo":
            if cfg.demo_policy is not None and cfg.bc_env_steps > 0:
                from policy.registry import resolve_policy

                demo = resolve_policy(cfg.demo_policy, scenario)
                obs_l, act_l, mask_l = [], [], []

                def fly_labelled(steps: int, by_actor: bool, sigma: float) -> None:
                    """``steps`` env steps flown by the demonstrator (or, ``by_actor``, by
                    the actor being cloned) with noise; the demonstrator labels each one."""
                    for _ in range(steps):
                        with torch.inference_mode():
                            target = action_to_unit(
                                demo.act(env.world.team_state()), limits, cfg.head
                            )
                            unit = lr.actor(env.obs) if by_actor else target
                        noise = sigma * torch.randn(
                            unit.shape, generator=run.noise_gen, device=run.device
                        )
                        tr = env.step((unit + noise).clamp(-1.0, 1.0))
                        store(tr)
                        obs_l.append(tr.obs)
                        act_l.append(target)
                        mask_l.append(tr.mask.float())
                        run.env_steps += 1
                        harvest()
                        log()

                fly_labelled(cfg.bc_env_steps, by_actor=False, sigma=cfg.demo_noise)
                run.phase = "bc"

                def clone(n_updates: int) -> None:
                    d_obs, d_act = torch.cat(obs_l), torch.cat(act_l)
                    d_mask = torch.cat(mask_l)
                    for _ in range(n_updates):
                        idx = torch.randint(
                            0,
                            d_obs.shape[0],
                            (cfg.batch_size,),
                            generator=run.noise_gen,
                            device=run.device,
                        )
                        losses["anchor_loss"] = lr.bc_step(d_obs[idx], d_act[idx], d_mask[idx])
                        log()

                clone(cfg.bc_updates)
                # DAgger (Ross et al., 2011): a clone drifts into states the demonstrator
                # never visits (on 5v2 the demonstrations above end before most captures);
                # the demonstrator labels where the clone flies, so it learns to recover.
                for _ in range(cfg.dagger_rounds):
                    run.phase = "dagger"
                    fly_labelled(cfg.dagger_env_steps, by_actor=True, sigma=cfg.dagger_noise)
                    clone(cfg.dagger_updates)
                    do_probe()
                    log(force=True)
                del obs_l, act_l, mask_l
                lr.set_anchor()
            run.phase = "warmup"
        if run.phase == "warmup":
            for _ in range(cfg.critic_warmup_updates if len(buf) else 0):
                losses["critic_loss"] = lr.update_critic(buf.sample(cfg.batch_size))
                lr.critic_target.load_state_dict(lr.critic.state_dict())
                log()
            do_probe()
            run.phase = "ddpg"
            win_success.clear()
            win_return.clear()
            win_ct.clear()

        # 3. DDPG.
        ddpg_start = run.env_steps
        while budget_fraction() < 1.0:
            with torch.no_grad():
                unit = lr.actor(env.obs)
                sigma = noise_sigma()
                if sigma > 0:
                    unit = unit + sigma * torch.randn(
                        unit.shape, generator=run.noise_gen, device=run.device
                    )
                unit = unit.clamp(-1.0, 1.0)
            store(env.step(unit))
            run.env_steps += 1
            harvest()
            if len(buf) >= cfg.batch_size:
                k = min((run.env_steps - ddpg_start) / cfg.anchor_decay_steps, 1.0)
                w_anchor = cfg.anchor_weight + k * (cfg.anchor_weight_end - cfg.anchor_weight)
                for _ in range(cfg.updates_per_step):
                    b = buf.sample(cfg.batch_size)
                    losses["critic_loss"] = lr.update_critic(b)
                    run.updates += 1
                    if run.updates % cfg.policy_delay == 0:
                        losses["actor_q"], losses["anchor_loss"] = lr.update_actor(
                            b, w_anchor, cfg.q_weight
                        )
                    lr.soft_update()
            log()
            now = time.monotonic()
            if now - last_probe >= cfg.probe_every_s:
                do_probe()
                last_probe = time.monotonic()
            if now - last_ckpt >= cfg.checkpoint_every_s:
                run.elapsed_s = now - t0
                run.save_resume()
                last_ckpt = now
        do_probe()
        run.elapsed_s = time.monotonic() - t0
        log(force=True)
        run.save_actor(
            "final.safetensors",
            {"probe_success": run.probe_last[0], "probe_capture_time_s": run.probe_last[1]},
        )
        run.save_resume()
    finally:
        csv_file.close()
        if tb is not None:
            tb.close()
    best = out / "best.safetensors"
    return best if best.exists() else out / "final.safetensors"


def _mean(xs: deque[float]) -> float:
    return float(sum(xs) / len(xs)) if xs else math.nan
