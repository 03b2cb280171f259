"""``swarmctl distill``: DAgger from privileged per-evader teachers into a checkpoint."""

from __future__ import annotations

import math
from pathlib import Path

import typer

from swarmctl.commands._common import (
    SCENARIO_HELP,
    fail,
    invalid_options,
    options_or_exit,
    scenario_or_exit,
)


def distill_cmd(
    scenario: str = typer.Option(..., "--scenario", "-s", help=SCENARIO_HELP),
    init: Path = typer.Option(
        ..., "--init", help="Checkpoint to start from: the student, and the `init` teacher."
    ),
    out: Path = typer.Option(..., "--out", help="Run directory: metrics.csv and checkpoints."),
    seed: int = typer.Option(0, "--seed"),
    rounds: int | None = typer.Option(None, "--rounds", help="DAgger rounds (default 24)."),
    envs: int | None = typer.Option(
        None, "--envs", help="Episodes against each evader per round (default 32)."
    ),
    updates: int | None = typer.Option(None, "--updates", help="Adam steps per round (400)."),
    lr: float | None = typer.Option(None, "--lr", help="Adam step size (1e-4)."),
    probe_episodes: int | None = typer.Option(
        None, "--probe-episodes", help="Episodes per evader per probe (default 100)."
    ),
    threads: int | None = typer.Option(None, "--threads", help="torch CPU threads (default 1)."),
    config: Path | None = typer.Option(
        None, "--config", help="TOML file of further DistillConfig fields (the options win)."
    ),
    quiet: bool = typer.Option(False, "--quiet", help="No progress bar."),
) -> None:
    """Distil per-evader teachers into one actor by DAgger (policy/distill.py).

    Each evader of the mixture has a teacher that knows which evader it faces: init (the
    starting checkpoint, frozen, so the student keeps what it does well) or a policy spec
    (course: the scripted pursuer that reads each evader's course, intercept, a checkpoint
    path). Every round the student flies fresh episodes against each evader, the teachers
    label the states it visits, and it regresses on the labels of the last rounds; it must
    tell the evaders apart from what it observes (its velocity memory). The default
    mixture: threat taught by init, zigzag taught by course, equal weights; --config sets
    \\[evaders] (evader = weight) and \\[teachers] (evader = teacher; an evader left
    out keeps its default teacher, where it has one).

    Probes every probe_every rounds; the best (the worst evader's success, then the
    capture time), with shipping_bar (default) only within one point and one second of
    round 0's against the scenario's own evader, lands in OUT/best.safetensors.
    """
    from pydantic import ValidationError
    from rich.console import Console
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    from policy.distill import DistillConfig, DistillProgress, check_teachers, distill
    from policy.errors import PolicyError

    sc = scenario_or_exit(scenario)
    if not init.is_file():
        fail(f"--init {init}: no such checkpoint file")
    overrides = options_or_exit(
        config,
        seed=seed,
        rounds=rounds,
        envs=envs,
        updates=updates,
        lr=lr,
        probe_episodes=probe_episodes,
        threads=threads,
    )
    try:
        cfg = DistillConfig(init=str(init), **overrides)
    except ValidationError as exc:
        invalid_options("distillation", exc)
    try:
        check_teachers(cfg, sc)
    except PolicyError as exc:
        fail(str(exc))

    console = Console(stderr=True)
    bar = Progress(
        TextColumn("[bold]round {task.fields[rnd]}"),
        BarColumn(),
        TextColumn("{task.percentage:>3.0f}%"),
        TextColumn("loss {task.fields[loss]}"),
        TextColumn("probe {task.fields[probe]}"),
        TimeElapsedColumn(),
        console=console,
        disable=quiet,
    )

    def fmt(s: float, t: float) -> str:
        return f"{100 * s:.0f}%" + ("" if math.isnan(t) else f" {t:.1f} s")

    with bar:
        task = bar.add_task("distill", total=cfg.rounds, rnd=0, loss="-", probe="-")

        def on_progress(p: DistillProgress) -> None:
            bar.update(
                task,
                completed=p.round,
                rnd=p.round,
                loss=f"{p.loss:.4f}",
                probe=", ".join(f"{k} {fmt(s, t)}" for k, (s, t) in p.probe.items()),
            )

        try:
            best = distill(cfg, sc, out, on_progress=on_progress)
        except PolicyError as exc:
            fail(str(exc))
    console.print(f"best checkpoint: {best}")


def register(app: typer.Typer) -> None:
    app.command("distill")(distill_cmd)
