"""``swarmctl train``: train a BRNN or MADDPG pursuit policy on one scenario."""

from __future__ import annotations

import math
from pathlib import Path

import typer

from swarmctl.commands._common import (
    DEVICE_HELP,
    SCENARIO_HELP,
    device_or_exit,
    fail,
    invalid_options,
    options_or_exit,
    scenario_or_exit,
)


def train_cmd(
    scenario: str = typer.Option(..., "--scenario", "-s", help=SCENARIO_HELP),
    algo: str = typer.Option("brnn", "--algo", help="brnn (the paper's method) or maddpg"),
    out: Path = typer.Option(..., "--out", help="Run directory: metrics.csv and checkpoints."),
    seed: int = typer.Option(0, "--seed"),
    device: str = typer.Option("cpu", "--device", help=DEVICE_HELP),
    budget: float | None = typer.Option(None, "--budget", help="Wall-clock budget in minutes."),
    episodes: int | None = typer.Option(None, "--episodes", help="Budget in training episodes."),
    resume: bool = typer.Option(False, "--resume", help="Continue the run in --out."),
    lr: float | None = typer.Option(None, "--lr", help="Learning rate of actor and critic."),
    gamma: float | None = typer.Option(None, "--gamma", help="Discount factor."),
    n_envs: int | None = typer.Option(None, "--n-envs", help="Episodes stepped together."),
    hidden: int | None = typer.Option(None, "--hidden", help="Hidden width of the networks."),
    demo: str | None = typer.Option(
        None, "--demo", help="Policy to clone before DDPG (default heuristic; 'none' for none)."
    ),
    threads: int | None = typer.Option(None, "--threads", help="torch CPU threads (default 1)."),
    config: Path | None = typer.Option(
        None, "--config", help="TOML file of further TrainConfig fields (the options win)."
    ),
    quiet: bool = typer.Option(False, "--quiet", help="No progress bar."),
) -> None:
    """Train a pursuit policy; the best probed actor lands in OUT/best.safetensors.

    Phases: demonstrations + behaviour cloning, critic warm-up, DDPG. Give a budget with
    --budget (minutes) or --episodes; --resume continues a run from OUT/resume.safetensors.
    """
    from pydantic import ValidationError
    from rich.console import Console
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    from policy.errors import PolicyError
    from policy.registry import PolicySpecError
    from policy.train import Progress as TrainProgress
    from policy.train import TrainConfig, train

    if algo not in ("brnn", "maddpg"):
        fail(f"--algo must be brnn or maddpg, got {algo!r}")
    device_or_exit(device)
    sc = scenario_or_exit(scenario)
    overrides = options_or_exit(
        config,
        lr_actor=lr,
        lr_critic=lr,
        gamma=gamma,
        n_envs=n_envs,
        hidden=hidden,
        threads=threads,
    )
    if demo is not None:
        overrides["demo_policy"] = None if demo == "none" else demo
    try:
        cfg = TrainConfig(
            scenario=scenario,
            algo=algo,
            seed=seed,
            device=device,
            budget_minutes=budget,
            episodes=episodes,
            **overrides,
        )
    except ValidationError as exc:
        invalid_options("training", exc)
    if cfg.dropout is not None:
        from swarmcore.team_loss import check_team_loss

        try:
            check_team_loss(cfg.dropout, sc.n_pursuers, sc.capture.count, sc.name)
        except ValueError as exc:
            fail(f"[dropout]: {exc}")

    console = Console(stderr=True)
    bar = Progress(
        TextColumn("[bold]{task.fields[phase]:>6}"),
        BarColumn(),
        TextColumn("{task.percentage:>3.0f}%"),
        TextColumn("ep {task.fields[episodes]}"),
        TextColumn("success {task.fields[success]}"),
        TextColumn("reward {task.fields[reward]}"),
        TextColumn("probe {task.fields[probe]}"),
        TimeElapsedColumn(),
        console=console,
        disable=quiet,
    )

    def fmt(x: float, pct: bool = False) -> str:
        if math.isnan(x):
            return "-"
        return f"{100 * x:.1f}%" if pct else f"{x:.1f}"

    with bar:
        task = bar.add_task(
            "train", total=1.0, phase="start", episodes=0, success="-", reward="-", probe="-"
        )

        def on_progress(p: TrainProgress) -> None:
            bar.update(
                task,
                completed=p.fraction,
                phase=p.phase,
                episodes=p.episodes,
                success=fmt(p.success_ma, True),
                reward=fmt(p.return_ma),
                probe=fmt(p.probe_success, True),
            )

        try:
            best = train(cfg, sc, out, resume=resume, on_progress=on_progress)
        except (PolicyError, PolicySpecError) as exc:
            fail(str(exc))
    console.print(f"best checkpoint: {best}")


def register(app: typer.Typer) -> None:
    app.command("train")(train_cmd)
