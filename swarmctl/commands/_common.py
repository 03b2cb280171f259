"""Helpers shared by the command modules: scenario arguments and error reporting."""

from __future__ import annotations

from pathlib import Path
from typing import Any, NoReturn

import typer
from rich.console import Console

from swarmcore import Scenario, ScenarioError, builtin_scenarios, load_scenario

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


def toml_options_or_exit(path: Path | None) -> dict[str, Any]:
    """The fields of a ``--config`` TOML file (``{}`` without one)."""
    if path is None:
        return {}
    import tomllib

    try:
        return tomllib.loads(path.read_text(encoding="utf-8"))
    except (OSError, tomllib.TOMLDecodeError) as exc:
        fail(f"--config {path}: {exc}")


def invalid_options(what: str, exc: Any) -> NoReturn:
    """Fail with one line per field of a pydantic ``ValidationError``."""
    fail(
        f"invalid {what} options:\n"
        + "\n".join(
            f"  - {'.'.join(str(p) for p in e['loc']) or 'options'}: {e['msg']}"
            for e in exc.errors()
        )
    )
