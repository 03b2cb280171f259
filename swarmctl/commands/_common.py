"""Helpers shared by the command modules: scenario arguments and error reporting."""

from __future__ import annotations

from typing import NoReturn

import typer
from rich.console import Console

from sitl_mock import Scenario, ScenarioError, builtin_scenarios, load_scenario

err_console = Console(stderr=True)

SCENARIO_HELP = (
    "A built-in scenario name (see `swarmctl scenarios`) or the path of a scenario TOML file."
)


def fail(message: str, code: int = 2) -> NoReturn:
    """Print a clear error on stderr and exit with ``code``."""
    err_console.print(f"[bold red]error:[/] {message}", highlight=False)
    raise typer.Exit(code)


def scenario_or_exit(name_or_path: str) -> Scenario:
    try:
        return load_scenario(name_or_path)
    except ScenarioError as exc:
        fail(str(exc))


def scenarios_or_exit(spec: str) -> list[Scenario]:
    """``all`` means every built-in scenario; otherwise a comma-separated list."""
    names = builtin_scenarios() if spec == "all" else [s for s in spec.split(",") if s]
    if not names:
        fail("no scenario given")
    return [scenario_or_exit(n) for n in names]
