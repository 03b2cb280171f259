"""Regenerate RESULTS.md and docs/figures/*.png from the shipped checkpoints.

One command from a clean clone: ``.venv/bin/python scripts/make_results.py``.

- Tables 2-4: every policy (rule-based, intercept, MADDPG, BRNN) on the same 1000
  seeded episodes per scenario through ``policy.evaluate``, the paper's figures beside.
- Training curves (paper Figs. 7, 9, 11): from ``docs/training/<algo>-<scenario>.csv``
  (and ``<algo>-<scenario>-es.csv`` for an evolution-strategies stage), the metrics of
  the runs that produced the shipped checkpoints.
- 3D trajectories (paper Figs. 8, 10, 12): episode 0 of the evaluation seeds flown by
  the shipped BRNN checkpoint, in 3D and the XY, XZ and YZ projections.
"""

from __future__ import annotations

import argparse
import csv
import math
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import torch

from policy.evaluate import EvalResult, evaluate
from policy.learned import shipped_checkpoint
from policy.registry import PolicySpecError, resolve_policy
from sitl_mock import builtin_scenarios, load_scenario
from sitl_mock.world import BatchedWorld

ROOT = Path(__file__).resolve().parent.parent
FIG = ROOT / "docs" / "figures"
TRAIN = ROOT / "docs" / "training"
SECTIONS = ROOT / "docs" / "results"
POLICIES = ("heuristic", "intercept", "maddpg", "brnn")
#: Issue 3's success targets for BRNN (the paper: 94.8 %, 90.3 %, 97.4 %).
TARGET_SUCCESS = {"3v1-fan": 0.95, "3v1-triangle": 0.91, "5v2": 0.975}
TARGET_TIME_RATIO = 0.75

METHOD = """## How the learned policies were trained

- Observation (`policy/obs.py`), reward (`policy/reward.py`), batched env
  (`policy/env.py`), BRNN actor-critic (`policy/networks.py`), MADDPG
  (`policy/maddpg.py`), one DDPG learner for both (`policy/ddpg.py`), loop and config
  (`policy/train.py`). Each checkpoint records its training config and git commit.
- Recipe (both algorithms, same recipe and budget in episodes per scenario):
  demonstrations by a scripted pursuer (pure pursuit on 3v1-fan, lead pursuit
  `intercept` on 3v1-triangle and 5v2: the better of the two in
  `docs/calibration-table.md`), behaviour cloning of the actor, critic warm-up, then
  DDPG (lr 1e-3, γ 0.95, κ 0.01, batch 256, one update per step of 128 episodes, actor
  every 2nd update, Gaussian noise 0.2 → 0.03) with the actor loss
  `-2.5 Q / mean|Q| + 0.2 |μ(s) - μ_bc(s)|²` (TD3+BC-style anchor to the cloned actor).
  The shipped actor is the best of the greedy probes (200 episodes on seeds disjoint
  from the evaluation seeds, one a minute). Budgets: 1100 episodes on 3v1-fan (best of
  seeds 0 and 1 by probe, for each algorithm) and a second stage of 1000 (below),
  1400 on 3v1-triangle (longer cloning phase), on 5v2 the better by probe of 700
  episodes and 450 with the longer cloning phase; `scripts/train_policies.sh` runs it
  all (about an hour and a half here).
- Second stage on 3v1-fan, for capture time (both algorithms, 1000 episodes each): the
  first stage's actor is cloned (3000 updates) and trained on with 10-step returns
  (`n_step`), γ 0.99 (a 10 s horizon instead of 2 s), a time cost of 0.1 per second per
  pursuer (`time_cost_per_s`), the dense terms at a tenth of the first stage's (so that
  loitering near the evader over the longer horizon does not pay more than the
  capture), 2000 critic warm-up updates and noise 0.1 → 0.03; the shipped actor is the
  fastest probe with at least 97 % success (`probe_min_success`). It took BRNN from
  46.1 s (0.92 x) to 40.5 s (0.81 x) at 99.1 % success, and MADDPG from 82.5 % and
  53.4 s to 92.5 % and 43.5 s. Both dip early (probe success 64 % for BRNN, 0 % for
  MADDPG, after some 700-1000 updates) and recover. A rerun of the same BRNN command
  gave 99.9 % and 40.6 s: the updates are the same for a seed (the last probes of both
  runs agree to the digit), but probes come on wall-clock time, so which actors are
  probed, and shipped, depends on the machine's load.
- What DDPG added: on 3v1-fan's first stage it took BRNN from the clone of pure
  pursuit (74.5-79 % probe) to 93.5 % (seed 0) and 100 % (seed 1: 99.9 % on the 1000
  evaluation episodes, 46.1 s) within 1100 episodes; MADDPG's runs fell below their
  clone and recovered to 86 % probe at best (82.5 % on evaluation, 53.4 s). The
  training curves of 3v1-fan show the second stage. On 3v1-triangle and 5v2 the
  best probe of both algorithms was the cloned actor before DDPG: within these budgets
  DDPG fine-tuning lowered success there, so those checkpoints are behaviour clones of
  the intercept reference and do not exceed it. On 5v2 the MADDPG clone with the longer
  cloning phase (5000 updates) is the better clone and beats BRNN: with parameters
  shared across five agents the BRNN clone stays further from the demonstrator.
- Why the anchor: plain DDPG from the cloned actor fell from 75 % to 6 % probe success on
  3v1-fan within 3000 updates; a fixed anchor weight of 1.0 kept the actor at the clone
  (mean squared deviation 1e-3) and learned nothing; 0.2 moves it and keeps it flying.
- Capture time: no learned policy reaches 0.75 x the rule-based pursuer's capture time
  on 3v1-fan or 5v2. With the first stage's reward (γ 0.95 at a 0.1 s step: a 2 s
  horizon) DDPG learns what pays over 2 s, closing speed and proximity, which pure
  pursuit already maximises; the second stage's horizon of 10 s cut 3v1-fan to 0.81 x.
  What stays: the approach (every policy here needs 30-35 s to come within 100 m of
  an evader that flees at 16 m/s from pursuers at 20 m/s) and 10-15 s of end game
  until a second pursuer is within the capture radius. Tried and not better on
  3v1-fan: γ 0.99 with one-step returns and the first stage's reward (probe 100 % →
  77 %, 52 s within 1600 updates); a second pass of the second stage from its own
  result (no probe beat its start); a third stage from the shipped actor with γ 0.995,
  20-step returns and a time cost of 0.2 per second (98.6 %, 40.0 s = 0.80 x on the
  1000 evaluation episodes: 0.6 s for 1000 more episodes per algorithm, not shipped);
  scripted lead pursuit with a fixed or distance-scaled lead, intercept horizons of 2
  and 4 s and a two-flank pincer (47.5-54.7 s, 500 episodes). The
  second stage on 5v2 (BRNN, from its shipped clone, 500-episode budget) fell from 93 %
  to 0-11 % probe success within 1600 updates and had not recovered after 380 episodes,
  so 5v2 keeps its first-stage checkpoints.
"""


def _pct(x: float | None) -> str:
    return "—" if x is None else f"{100 * x:.1f} %"


def _row(r: EvalResult, heur_t: float | None) -> str:
    lo, hi = r.success_ci95
    ct, ratio = "—", "—"
    if r.capture_time_s_mean is not None and r.capture_time_s_ci95 is not None:
        c_lo, c_hi = r.capture_time_s_ci95
        ct = f"{r.capture_time_s_mean:.1f} s ({c_lo:.1f}–{c_hi:.1f})"
        if heur_t:
            ratio = f"{r.capture_time_s_mean / heur_t:.2f}"
    paper_t = "—" if r.paper_capture_time_s is None else f"{r.paper_capture_time_s:.1f} s"
    return (
        f"| {r.policy} | {100 * r.success_rate:.1f} % ({100 * lo:.1f}–{100 * hi:.1f}) "
        f"| {_pct(r.paper_success)} | {ct} | {paper_t} | {ratio} "
        f"| {100 * r.escape_rate:.1f} % | {100 * r.timeout_rate:.1f} % |"
    )


def _targets(name: str, by: dict[str, EvalResult]) -> list[str]:
    brnn, heur, mad = by.get("brnn"), by.get("heuristic"), by.get("maddpg")
    if brnn is None:
        return ["Targets: no BRNN checkpoint shipped for this scenario."]

    def mark(ok: bool) -> str:
        return "met" if ok else "**not met**"

    out = [
        f"Targets: success >= {100 * TARGET_SUCCESS[name]:.1f} %: "
        f"{mark(brnn.success_rate >= TARGET_SUCCESS[name])}"
    ]
    if heur is not None and heur.capture_time_s_mean and brnn.capture_time_s_mean:
        ratio = brnn.capture_time_s_mean / heur.capture_time_s_mean
        out[-1] += (
            f"; capture time <= {TARGET_TIME_RATIO} x heuristic ({ratio:.2f}): "
            f"{mark(ratio <= TARGET_TIME_RATIO)}"
        )
    if mad is not None:
        out[-1] += f"; beats MADDPG on success: {mark(brnn.success_rate > mad.success_rate)}"
    return out


def curves(name: str) -> Path | None:
    """Training curves of the shipped checkpoints: DAgger and DDPG (reward, success), and
    the evolution-strategies stage where one was run (``<algo>-<name>-es.csv``)."""
    runs = {a: TRAIN / f"{a}-{name}.csv" for a in ("brnn", "maddpg")}
    es_runs = {a: TRAIN / f"{a}-{name}-es.csv" for a in ("brnn", "maddpg")}
    if not any(p.exists() for p in runs.values()):
        return None
    has_es = any(p.exists() for p in es_runs.values())
    fig, axes = plt.subplots(1, 3 if has_es else 2, figsize=(16 if has_es else 11, 4))
    for algo, path in runs.items():
        if not path.exists():
            continue
        rows = [r for r in csv.DictReader(path.open()) if r["phase"] in ("dagger", "ddpg")]
        ep = [int(r["episodes"]) for r in rows]
        for ax, key, label in (
            (axes[0], "return_ma", "return"),
            (axes[1], "success_ma", "success"),
        ):
            ys = [float(r[key]) for r in rows]
            ax.plot(ep, ys, label=f"{algo} ({label}, moving 200 episodes)")
        pr = [
            (int(r["episodes"]), float(r["probe_success"]))
            for r in rows
            if not math.isnan(float(r["probe_success"]))
        ]
        if pr:
            axes[1].plot(*zip(*pr, strict=True), "--", label=f"{algo} (greedy probe)")
    axes[0].set(xlabel="training episodes", ylabel="mean episode reward per agent")
    axes[1].set(xlabel="training episodes", ylabel="success rate", ylim=(0, 1))
    if has_es:
        for algo, path in es_runs.items():
            if not path.exists():
                continue
            rows = list(csv.DictReader(path.open()))
            ep = [int(r["episodes"]) for r in rows]
            axes[2].plot(ep, [float(r["score_s"]) for r in rows], label=f"{algo} (score)")
            pr = [
                (int(r["episodes"]), float(r["probe_capture_time_s"]))
                for r in rows
                if not math.isnan(float(r["probe_capture_time_s"]))
            ]
            if pr:
                axes[2].plot(*zip(*pr, strict=True), "--", label=f"{algo} (probe capture time)")
        axes[2].set(xlabel="ES episodes (all candidates)", ylabel="seconds")
        axes[2].set_title("evolution strategies", fontsize=9)
    for ax in axes:
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.suptitle(f"{name}: training, BRNN vs MADDPG")
    fig.tight_layout()
    out = FIG / f"training-{name}.png"
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def trajectory(name: str, seed: int) -> Path | None:
    sc = load_scenario(name)
    if shipped_checkpoint("brnn", name) is None:
        return None
    pol = resolve_policy("brnn", sc)
    world = BatchedWorld(sc, 1, seed=seed)
    p_tr, e_tr = [world.p_pos[0].clone()], [world.e_pos[0].clone()]
    with torch.inference_mode():
        while bool(world.running.any()):
            world.step(pol.act(world.team_state()))
            p_tr.append(world.p_pos[0].clone())
            e_tr.append(world.e_pos[0].clone())
    p, e = torch.stack(p_tr), torch.stack(e_tr)  # (T, N, 3)
    fig = plt.figure(figsize=(12, 9))
    ax3 = fig.add_subplot(2, 2, 1, projection="3d")
    views = [
        (fig.add_subplot(2, 2, k), i, j, lab)
        for k, i, j, lab in ((2, 0, 1, "XY"), (3, 0, 2, "XZ"), (4, 1, 2, "YZ"))
    ]
    colour = 0
    for tr, style, kind in ((p, "-", "pursuer"), (e, "--", "evader")):
        for n in range(tr.shape[1]):
            xs = tr[:, n].numpy()
            lab, c = f"{kind} {n}", f"C{colour}"
            colour += 1
            ax3.plot(xs[:, 0], xs[:, 1], xs[:, 2], style, color=c, label=lab)
            ax3.scatter(*xs[0], marker="o", s=12, color=c)
            for ax, i, j, _ in views:
                ax.plot(xs[:, i], xs[:, j], style, color=c, label=lab)
                ax.plot(xs[0, i], xs[0, j], "o", ms=3, color=c)
    ax3.set(xlabel="x east [m]", ylabel="y north [m]", zlabel="z up [m]")
    for ax, _i, _j, lab in views:
        ax.set(title=lab, xlabel=f"{lab[0].lower()} [m]", ylabel=f"{lab[1].lower()} [m]")
        ax.grid(alpha=0.3)
    views[0][0].legend(fontsize=7)
    outcome = ["running", "captured", "escaped", "timeout"][int(world.outcome[0])]
    fig.suptitle(
        f"{name}: BRNN, evaluation episode 0 (seed {seed}): {outcome} "
        f"after {float(world.t_s[0]):.1f} s"
    )
    fig.tight_layout()
    out = FIG / f"trajectory-{name}.png"
    fig.savefig(out, dpi=100)
    plt.close(fig)
    return out


def scenario_section(name: str, episodes: int, seed: int) -> str:
    """Evaluate every policy on ``name`` and render its section (table, targets, figures)."""
    sc = load_scenario(name)
    pols = []
    for spec in POLICIES:
        try:
            pols.append(resolve_policy(spec, sc))
        except PolicySpecError as exc:  # a missing checkpoint is reported, not fatal
            print(f"{name}: skipping {spec}: {exc}")
    res = evaluate(sc, pols, episodes=episodes, seed=seed)
    heur_t = next((r.capture_time_s_mean for r in res if r.policy == "heuristic"), None)
    by = {r.policy: r for r in res}
    lines = [
        f"## {name} (scenario v{sc.version})",
        "",
        f"{episodes} episodes per policy, evaluation seed {seed}.",
        "",
        "| policy | success (95 % CI) | paper | capture time (95 % CI) | paper "
        "| t / heuristic | escaped | timeout |",
        "|---|---|---:|---|---:|---:|---:|---:|",
        *[_row(r, heur_t) for r in res],
        "",
        *_targets(name, by),
        "",
    ]
    for path in (curves(name), trajectory(name, seed)):
        if path is not None:
            lines += [f"![{path.stem}](docs/figures/{path.name})", ""]
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--episodes", type=int, default=1000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--scenario", action="append", help="evaluate only these (repeatable)")
    ap.add_argument("--assemble", action="store_true", help="only assemble the saved sections")
    ap.add_argument("--out", type=Path, default=ROOT / "RESULTS.md")
    args = ap.parse_args()
    torch.set_num_threads(1)
    FIG.mkdir(parents=True, exist_ok=True)
    SECTIONS.mkdir(parents=True, exist_ok=True)
    names = builtin_scenarios()
    todo = [] if args.assemble else (args.scenario or names)
    for name in todo:
        (SECTIONS / f"{name}.md").write_text(
            scenario_section(name, args.episodes, args.seed), encoding="utf-8"
        )
        print(f"{name}: done", flush=True)
    lines = [
        "# Results",
        "",
        "Regenerate everything: `.venv/bin/python scripts/make_results.py` (1000 episodes "
        "per policy and scenario, evaluation seed 0, every policy on the same episodes "
        "through `policy.evaluate`; one scenario: `--scenario NAME`). The paper's figures "
        "are beside ours; `t / heuristic` is the mean capture time over the rule-based "
        "pursuer's; `intercept` is the scripted lead-pursuit reference.",
        "",
    ]
    for name in names:
        sec = SECTIONS / f"{name}.md"
        lines.append(
            sec.read_text(encoding="utf-8")
            if sec.exists()
            else f"## {name}\n\nNot evaluated yet.\n"
        )
    lines.append(METHOD)
    sens = ROOT / "docs" / "sensitivity.md"
    lines += [
        "## Sensitivity (paper §4.4, Tables 7-8)",
        "",
        "One seed per point, 400 training episodes: the spread between points is within the "
        "spread between seeds and budgets (the same lr 1e-3, γ 0.95 reached 90.2 % with "
        "1100 episodes in the main run), so this budget does not rank the settings.",
        "",
    ]
    if sens.exists():
        lines.append(sens.read_text(encoding="utf-8"))
    else:
        lines.append("Not run yet: `.venv/bin/python scripts/sensitivity.py`.")
    args.out.write_text("\n".join(lines) + "\n", encoding="utf-8")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
