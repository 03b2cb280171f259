"""``swarmctl eval``: success rate and capture time of policies, on the same seeds."""

from __future__ import annotations

import json
from pathlib import Path

import typer
from rich.console import Console
from rich.table import Table

from swarmctl.commands._common import (
    DEVICE_HELP,
    RAY_HELP,
    SCENARIO_HELP,
    WORKERS_HELP,
    device_or_exit,
    executor_or_exit,
    fail,
    scenarios_or_exit,
)

#: ``--dynamics``: the pursuers' vehicle model in the evaluation world.
DYNAMICS = ("pointmass", "randomized", "multirotor")


def _pct(x: float | None) -> str:
    return "—" if x is None else f"{100 * x:.1f} %"


def _sec(x: float | None) -> str:
    return "—" if x is None else f"{x:.1f} s"


def markdown_table(results: list) -> str:
    """The results as a Markdown table, the paper's figures beside ours."""
    lines = [
        "| scenario | policy | episodes | success (95 % CI) | paper "
        "| capture time (95 % CI) | paper |",
        "|---|---|---:|---|---:|---|---:|",
    ]
    for r in results:
        lo, hi = r.success_ci95
        ct = "—"
        if r.capture_time_s_mean is not None:
            c_lo, c_hi = r.capture_time_s_ci95
            ct = f"{r.capture_time_s_mean:.1f} s ({c_lo:.1f}–{c_hi:.1f})"
        lines.append(
            f"| {r.scenario} v{r.scenario_version} | {r.policy} | {r.episodes} | "
            f"{100 * r.success_rate:.1f} % ({100 * lo:.1f}–{100 * hi:.1f}) "
            f"| {_pct(r.paper_success)} "
            f"| {ct} | {_sec(r.paper_capture_time_s)} |"
        )
    return "\n".join(lines) + "\n"


def eval_cmd(
    scenario: str = typer.Option("all", "--scenario", "-s", help=SCENARIO_HELP + " Or `all`."),
    policy: str = typer.Option(
        "heuristic",
        "--policy",
        "-p",
        help="Comma-separated policies, all run on the same seeds: heuristic (the paper's "
        "rule-based pursuer), intercept (scripted lead pursuit), course (lead pursuit on "
        "each evader's averaged course, the capture count of pursuers assigned to each: the "
        "zigzag evader's teacher of swarmctl distill), brnn, maddpg (the shipped "
        "checkpoints for the scenario) or the path of a checkpoint file.",
    ),
    episodes: int = typer.Option(1000, "--episodes", "-n", min=1, help="Episodes per policy."),
    seed: int = typer.Option(0, "--seed", help="Seed of the evaluation episodes."),
    device: str = typer.Option("cpu", "--device", help=DEVICE_HELP),
    as_json: bool = typer.Option(False, "--json", help="One JSON object per scenario and policy."),
    markdown: Path | None = typer.Option(
        None, "--markdown", help="Also write the table as Markdown to this file."
    ),
    evader: str | None = typer.Option(
        None,
        "--evader",
        help="Evader strategy for every scenario: threat (the calibrated default), straight, "
        "hover, zigzag or learned (a trained evader network: --evader-checkpoint, or the one "
        "shipped for the scenario); default: each scenario's own (threat in the built-in ones).",
    ),
    evader_checkpoint: Path | None = typer.Option(
        None,
        "--evader-checkpoint",
        help="The learned evader's checkpoint (safetensors; scripts/train_evader.py), for "
        "--evader learned or a scenario whose evader is learned; default: the shipped one.",
    ),
    dynamics: str = typer.Option(
        "pointmass",
        "--dynamics",
        help="pointmass (the frozen world), randomized (per-episode top speed, attitude "
        "lag, thrust error, latency, observation noise and stale telemetry; the defaults of "
        "swarmcore.randomization.RandomizationConfig) or multirotor (attitude and rate "
        "loops, yaw slew limit, motor lag, drag, gusts: swarmcore.multirotor).",
    ),
    drag_ff: bool = typer.Option(
        False,
        "--drag-ff",
        help="Add the drag each pursuer meets (fitted online from what it observes) to the "
        "policies' thrust, as swarmctl engage --drag-ff does (policy.drag_comp); the "
        "rule-based pursuer cancels drag itself and flies as it is. Policies so flown are "
        "named NAME+drag-ff.",
    ),
    team_loss: str | None = typer.Option(
        None,
        "--team-loss",
        help="K@S: K pursuers (random per episode, the same for every policy) leave the "
        "team at S seconds: not observed, not moving, no longer a threat (e.g. 1@10).",
    ),
    ray: str | None = typer.Option(None, "--ray", metavar="[ADDRESS]", help=RAY_HELP),
    workers: int | None = typer.Option(None, "--workers", help=WORKERS_HELP),
    chunk: int = typer.Option(
        2048,
        "--chunk",
        min=1,
        help="Episodes flown together, one task each (chunk k has seed S + 1000003 k); "
        "the figures depend on it, not on --ray.",
    ),
) -> None:
    """Evaluate policies on the same seeded episodes, beside the paper's figures.

    Reports the success rate with its 95 % Wilson interval and the mean capture time of
    the successful episodes with its 95 % interval.
    """
    from policy.drag_comp import DragCompensated, compensates_drag
    from policy.evader_net import EvaderSpecError, resolve_evader
    from policy.evaluate import evaluate
    from policy.executor import ClusterError
    from policy.registry import PolicySpecError, resolve_policy
    from swarmcore.evader import EVADERS, LEARNED_EVADER, with_evader
    from swarmcore.randomization import RandomizationConfig
    from swarmcore.team_loss import check_team_loss, parse_team_loss

    device_or_exit(device)
    if evader is not None and evader not in EVADERS:
        fail(f"--evader {evader!r}: unknown evader; expected one of {', '.join(EVADERS)}")
    if evader_checkpoint is not None and evader not in (None, LEARNED_EVADER):
        fail(f"--evader-checkpoint flies the learned evader; --evader is {evader!r}")
    if dynamics not in DYNAMICS:
        fail(f"--dynamics {dynamics!r}: unknown dynamics; expected one of {', '.join(DYNAMICS)}")
    randomization = RandomizationConfig() if dynamics == "randomized" else None
    loss = None
    if team_loss is not None:
        try:
            loss = parse_team_loss(team_loss)
        except ValueError as exc:
            fail(f"--team-loss: {exc}")
    console = Console(stderr=True)
    plan = []  # every scenario's policies resolved before anything flies or starts
    for sc in scenarios_or_exit(scenario):
        if evader is not None:
            sc = with_evader(sc, evader)
        if loss is not None:
            try:
                check_team_loss(loss, sc.n_pursuers, sc.capture.count, sc.name)
            except ValueError as exc:
                fail(f"--team-loss {team_loss}: {exc}")
        try:
            policies = [resolve_policy(p.strip(), sc) for p in policy.split(",") if p.strip()]
        except PolicySpecError as exc:
            fail(str(exc))
        except Exception as exc:  # a checkpoint that cannot be loaded: say why and stop
            fail(f"{sc.name}: {exc}")
        if not policies:
            fail("no policy given")
        if drag_ff:
            policies = [p if compensates_drag(p) else DragCompensated(p, sc) for p in policies]
        learned = None
        if sc.evader.strategy == LEARNED_EVADER:
            try:
                learned = resolve_evader(evader_checkpoint, sc)
            except EvaderSpecError as exc:
                fail(f"--evader learned, {sc.name}: {exc}")
        elif evader_checkpoint is not None:
            fail(f"--evader-checkpoint: {sc.name} flies the {sc.evader.strategy!r} evader")
        plan.append((sc, policies, learned))
    all_results = []
    executor = executor_or_exit(ray, workers)
    try:
        for sc, policies, learned in plan:
            with console.status(f"{sc.name}: {episodes} episodes x {len(policies)} policies"):
                results = evaluate(
                    sc,
                    policies,
                    episodes=episodes,
                    seed=seed,
                    device=device,
                    randomization=randomization,
                    team_loss=loss,
                    executor=executor,
                    chunk=chunk,
                    dynamics="multirotor" if dynamics == "multirotor" else "pointmass",
                    evader=learned,
                )
            all_results.extend(results)
            if as_json:
                for r in results:
                    print(json.dumps(r.to_json()))
    except ClusterError as exc:
        fail(str(exc))
    finally:
        executor.close()
    if markdown is not None:
        markdown.parent.mkdir(parents=True, exist_ok=True)
        markdown.write_text(markdown_table(all_results), encoding="utf-8")
    if as_json:
        return
    world = f"evader {evader or 'scenario'}, {dynamics}"
    if loss is not None:
        world += f", team loss {loss.count} at {loss.at_s:g} s"
    table = Table(title=f"evaluation: {episodes} episodes per policy, seed {seed} ({world})")
    for col in (
        "scenario",
        "policy",
        "success",
        "95 % CI",
        "paper",
        "capture time",
        "95 % CI",
        "paper",
        "escaped",
        "timeout",
    ):
        table.add_column(col, justify="right" if col not in ("scenario", "policy") else "left")
    for r in all_results:
        lo, hi = r.success_ci95
        ci_t = "—"
        if r.capture_time_s_ci95 is not None:
            ci_t = f"{r.capture_time_s_ci95[0]:.1f}–{r.capture_time_s_ci95[1]:.1f}"
        table.add_row(
            f"{r.scenario} v{r.scenario_version}",
            r.policy,
            _pct(r.success_rate),
            f"{100 * lo:.1f}–{100 * hi:.1f}",
            _pct(r.paper_success),
            _sec(r.capture_time_s_mean),
            ci_t,
            _sec(r.paper_capture_time_s),
            _pct(r.escape_rate),
            _pct(r.timeout_rate),
        )
    # Which checkpoint each learned row flew: the id `swarmctl policy` and the control
    # plane give an uploaded policy (its sha256), shortened.
    flown = {f"{r.scenario} {r.policy}": r.checkpoint_sha256 for r in all_results}
    named = [f"{k} {v[:12]}" for k, v in flown.items() if v is not None]
    if named:
        table.caption = "checkpoints (sha256): " + ", ".join(named)
    Console().print(table)


def register(app: typer.Typer) -> None:
    app.command("eval")(eval_cmd)
