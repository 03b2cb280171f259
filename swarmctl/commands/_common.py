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
    from rich.markup import escape

    # Escaped: a message quoting brackets (``swarmctl[cluster]``) is text, not markup.
    # Soft-wrapped: the terminal folds long lines itself; rich's hard breaks would cut a
    # path in the message in two (``broken.t\noml``) for whoever copies it.
    err_console.print(f"[bold red]error:[/] {escape(message)}", highlight=False, soft_wrap=True)
    raise typer.Exit(code)


DEVICE_HELP = "torch device: cpu, or cuda (cuda:N) where a CUDA GPU and a CUDA build of torch are."


def device_or_exit(device: str) -> str:
    """``--device`` checked before any work: a device torch names and this machine has."""
    import torch

    try:
        kind = torch.device(device).type
    except RuntimeError:
        fail(f"--device {device!r}: expected cpu or cuda (cuda:N)")
    if kind not in ("cpu", "cuda"):
        fail(f"--device {device!r}: expected cpu or cuda (cuda:N)")
    if kind == "cuda" and not torch.cuda.is_available():
        fail(
            f"--device {device}: no CUDA device is available on this machine "
            f"(torch {torch.__version__}, built with CUDA {torch.version.cuda or 'none'})"
        )
    return device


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


def options_or_exit(path: Path | None, **given: object) -> dict[str, Any]:
    """The fields of a ``--config`` TOML file with the options the user gave on top (an
    option left out, None, keeps the file's value or the model's default)."""
    fields = toml_options_or_exit(path)
    fields.update({k: v for k, v in given.items() if v is not None})
    return fields


def invalid_options(what: str, exc: Any) -> NoReturn:
    """Fail with one line per field of a pydantic ``ValidationError``."""
    fail(
        f"invalid {what} options:\n"
        + "\n".join(
            f"  - {'.'.join(str(p) for p in e['loc']) or 'options'}: {e['msg']}"
            for e in exc.errors()
        )
    )


#: Options whose value may be left out, and the value they then take.
OPTIONAL_VALUES = {"--ray": "local"}

RAY_HELP = (
    "Spread the work over Ray workers. Alone: a local Ray runtime (loopback only, as many "
    "workers as CPUs or --workers); with ADDRESS (HOST:PORT of a head started by "
    "`ray start --head`, or `auto`): that cluster (deploy/RAY.md). Same results as without. "
    "Needs the cluster extra: pip install 'swarmctl[cluster]'."
)
WORKERS_HELP = "With --ray: how many tasks run at once (default: the runtime's CPUs)."


def fill_optional_values(argv: list[str]) -> list[str]:
    """``--ray`` given without a value (last, or before another option) gets its default,
    since Typer options always take one: ``--ray --episodes 9`` -> ``--ray local ...``."""
    out: list[str] = []
    for i, arg in enumerate(argv):
        out.append(arg)
        if arg in OPTIONAL_VALUES and (i + 1 == len(argv) or argv[i + 1].startswith("-")):
            out.append(OPTIONAL_VALUES[arg])
    return out


def executor_or_exit(ray: str | None, workers: int | None, threads: int = 1) -> Any:
    """The executor ``--ray`` / ``--workers`` ask for (this process without ``--ray``)."""
    from policy.executor import ClusterError, make_executor

    if ray is None and workers is not None:
        fail("--workers needs --ray")
    if workers is not None and workers < 1:
        fail(f"--workers must be at least 1, got {workers}")
    if ray is not None:
        where = "a local Ray runtime" if ray == "local" else f"the Ray cluster at {ray}"
        err_console.print(f"connecting to {where} ...", highlight=False)
    try:
        return make_executor(ray, workers=workers, threads=threads)
    except ClusterError as exc:
        fail(str(exc))
