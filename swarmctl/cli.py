"""The ``swarmctl`` command line: one Typer app, one module per command group.

Each command lives in ``swarmctl/commands/<name>.py`` and registers itself through a
``register(app)`` function, so a command's imports (torch, FastAPI, MAVSDK) are paid only
when that module is loaded and the modules stay small.
"""

from __future__ import annotations

import importlib

import typer

app = typer.Typer(
    name="swarmctl",
    help="Fly a team of pursuer UAVs against intruders with a learned cooperative policy.",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    add_completion=False,
)


@app.callback()
def _root() -> None:
    """Fly a team of pursuer UAVs against intruders with a learned cooperative policy."""


# Command modules, in the order --help lists them.
_COMMANDS = (
    "scenarios",
    "eval",
    "train",
    "finetune",
    "engage",
    "sitl",
    "serve",
    "policy_cmd",
)

for _name in _COMMANDS:
    importlib.import_module(f"swarmctl.commands.{_name}").register(app)


def main() -> None:
    import sys

    from swarmctl.commands._common import fill_optional_values

    app(args=fill_optional_values(sys.argv[1:]))


if __name__ == "__main__":
    main()
