"""The ``swarmctl`` command line: one Typer app, one module per command group.

Each command lives in ``swarmctl/commands/<name>.py`` and registers itself through a
``register(app)`` function, so a command's imports (torch, FastAPI, MAVSDK) are paid only
when that module is loaded and the modules stay small.
"""

from __future__ import annotations

import importlib
import inspect
import re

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
    "distill",
    "engage",
    "sitl",
    "serve",
    "policy_cmd",
)

for _name in _COMMANDS:
    importlib.import_module(f"swarmctl.commands.{_name}").register(app)

# A line that starts a list item keeps its break.
_ITEM = re.compile(r"^\s*(?:[-*]|\d+\.)\s")


def reflow_help(doc: str) -> str:
    """A command's docstring as ``--help`` shows it: each paragraph's lines joined, so that
    the terminal wraps them (Typer keeps a docstring's line breaks, and lines written for
    the source's width came out ragged at 80 columns); paragraphs stay apart at their blank
    lines, and a list item keeps its own line."""
    paragraphs = []
    for para in inspect.cleandoc(doc).split("\n\n"):
        lines: list[str] = []
        for line in para.splitlines():
            if lines and not _ITEM.match(line):
                lines[-1] += " " + line.strip()
            else:
                lines.append(line.rstrip())
        paragraphs.append("\n".join(lines))
    return "\n\n".join(paragraphs)


def _reflow_commands(typer_app: typer.Typer) -> None:
    for info in typer_app.registered_commands:
        if info.help is None and info.callback is not None and info.callback.__doc__:
            info.help = reflow_help(info.callback.__doc__)
    for group in typer_app.registered_groups:
        if group.typer_instance is not None:
            _reflow_commands(group.typer_instance)


_reflow_commands(app)


def main() -> None:
    import sys

    from swarmctl.commands._common import fill_optional_values

    app(args=fill_optional_values(sys.argv[1:]))


if __name__ == "__main__":
    main()
