"""``swarmctl finetune``: evolution strategies on a trained checkpoint, for capture time."""

from __future__ import annotations

import math
from pathlib import Path

import typer

from swarmctl.commands._common import (
    RAY_HELP,
    SCENARIO_HELP,
    WORKERS_HELP,
    executor_or_exit,
    fail,
    invalid_options,
    options_or_exit,
    scenario_or_exit,
)


def finetune_cmd(
    scenario: str = typer.Option(..., "--scenario", "-s", help=SCENARIO_HELP),
    init: Path = typer.Option(
        ..., "--init", help="Checkpoint to start from (a `swarmctl train` result)."
    ),
    out: Path = typer.Option(..., "--out", help="Run directory: metrics.csv and checkpoints."),
    seed: int = typer.Option(0, "--seed"),
    budget: float | None = typer.Option(None, "--budget", help="Wall-clock budget in minutes."),
    generations: int | None = typer.Option(None, "--generations", help="Budget in generations."),
    population: int | None = typer.Option(
        None, "--population", help="Perturbed actors per generation, even (default 32)."
    ),
    episodes: int | None = typer.Option(
        None, "--episodes", help="Episodes each candidate flies per generation (default 64)."
    ),
    sigma: float | None = typer.Option(None, "--sigma", help="Perturbation scale (0.01)."),
    lr: float | None = typer.Option(None, "--lr", help="Adam step size (0.002)."),
    threads: int | None = typer.Option(None, "--threads", help="torch CPU threads (default 1)."),
    config: Path | None = typer.Option(
        None, "--config", help="TOML file of further ESConfig fields (the options win)."
    ),
    quiet: bool = typer.Option(False, "--quiet", help="No progress bar."),
    ray: str | None = typer.Option(None, "--ray", metavar="[ADDRESS]", help=RAY_HELP),
    workers: int | None = typer.Option(None, "--workers", help=WORKERS_HELP),
) -> None:
    """Fine-tune a checkpoint's actor by evolution strategies on whole episodes.

    The score of an episode is its capture time, or a failure cost when the evaders are
    not all captured (1.5 x the time limit unless fail_cost_s is set), so one objective in
    seconds holds success and speed; fail_score = "distance" in --config adds to a
    failure the distance it still had to close over the pursuers' top speed, so that
    candidates that all fail are ranked too. Every candidate flies the same episodes (common
    random numbers); the fastest greedy probe with at least min_success (0.97) lands in
    OUT/best.safetensors with the starting checkpoint's metadata and an "es" stage; with
    shipping_bar = true only a probe within one point of success and one second of capture
    time of generation 0's, on the scenario's own evader, can be it.

    With --ray each generation's candidates are cut into one slice per worker.

    A mixture of evaders: an \\[evaders] table in --config (scripted strategy = weight,
    e.g. threat = 1, zigzag = 1): each candidate flies its episodes against each, scored
    by the weighted mean; the probe's success is then the worst evader's.

    A memory of the evaders' course: vel_memory_s = 8 in --config gives the init's
    observation each evader's velocity averaged over 8 s, its new inputs at zero weight
    (generation 0 flies as the init; OUT/init.safetensors is that widened start).
    """
    from pydantic import ValidationError
    from rich.console import Console
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    from policy.errors import PolicyError
    from policy.es import ESConfig, ESProgress, es_finetune

    sc = scenario_or_exit(scenario)
    if not init.is_file():
        fail(f"--init {init}: no such checkpoint file")
    overrides = options_or_exit(
        config,
        seed=seed,
        budget_minutes=budget,
        generations=generations,
        population=population,
        episodes=episodes,
        sigma=sigma,
        lr=lr,
        threads=threads,
    )
    try:
        cfg = ESConfig(init=str(init), **overrides)
    except ValidationError as exc:
        invalid_options("fine-tuning", exc)
    if cfg.dropout is not None:
        from swarmcore.team_loss import check_team_loss

        try:
            check_team_loss(cfg.dropout, sc.n_pursuers, sc.capture.count, sc.name)
        except ValueError as exc:
            fail(f"[dropout]: {exc}")
    executor = executor_or_exit(ray, workers, threads=cfg.threads)

    console = Console(stderr=True)
    bar = Progress(
        TextColumn("[bold]gen {task.fields[gen]}"),
        BarColumn(),
        TextColumn("{task.percentage:>3.0f}%"),
        TextColumn("score {task.fields[score]}"),
        TextColumn("success {task.fields[success]}"),
        TextColumn("probe {task.fields[probe]}"),
        TimeElapsedColumn(),
        console=console,
        disable=quiet,
    )

    def fmt(x: float, unit: str = "") -> str:
        return "-" if math.isnan(x) else f"{x:.1f}{unit}"

    with bar:
        task = bar.add_task("es", total=1.0, gen=0, score="-", success="-", probe="-")

        def on_progress(p: ESProgress) -> None:
            bar.update(
                task,
                completed=p.fraction,
                gen=p.generation,
                score=fmt(p.score_s, " s"),
                success=fmt(100 * p.success, "%"),
                probe=f"{fmt(100 * p.probe_success, '%')} {fmt(p.probe_capture_time_s, ' s')}",
            )

        try:
            best = es_finetune(cfg, sc, out, on_progress=on_progress, executor=executor)
        except PolicyError as exc:
            fail(str(exc))
        finally:
            executor.close()
    console.print(f"best checkpoint: {best}")


def register(app: typer.Typer) -> None:
    app.command("finetune")(finetune_cmd)
