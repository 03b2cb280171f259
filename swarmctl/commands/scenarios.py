"""``swarmctl scenarios``: the built-in scenarios and their key figures."""

from __future__ import annotations

import json

import typer
from rich.console import Console
from rich.table import Table

from swarmcore import builtin_scenarios, load_scenario


def scenarios(
    as_json: bool = typer.Option(False, "--json", help="Print one JSON object per scenario."),
) -> None:
    """List the built-in scenarios with their key figures.

    Any `--scenario` option also takes the path of your own TOML file; start from
    `swarmcore/scenarios/*.toml`.
    """
    rows = [load_scenario(n) for n in builtin_scenarios()]
    if as_json:
        for sc in rows:
            print(json.dumps(sc.model_dump(), sort_keys=True))
        return
    table = Table(title="built-in scenarios")
    for col in ("name", "ver", "teams", "deployment", "arena", "v_max p/e", "capture", "max time"):
        table.add_column(col)
    for sc in rows:
        table.add_row(
            sc.name,
            str(sc.version),
            f"{sc.n_pursuers}v{sc.n_evaders}",
            f"{sc.deployment.kind} @ {sc.deployment.range_m:.0f} m",
            f"r {sc.arena.radius_m:.0f} m, {sc.arena.alt_min_m:.0f}-{sc.arena.alt_max_m:.0f} m",
            f"{sc.pursuer.v_max_m_s:.0f}/{sc.evader.v_max_m_s:.0f} m/s",
            f"{sc.capture.count} within {sc.capture.radius_m:.0f} m",
            f"{sc.timing.max_time_s:.0f} s",
        )
    Console().print(table)


def register(app: typer.Typer) -> None:
    app.command("scenarios")(scenarios)
