"""Every command's ``--help`` renders, and says what its source says.

Typer renders help through rich markup, where ``[evaders]`` is a tag and vanishes
unless escaped: the config tables a help text names (``[evaders]``, ``[dropout]``,
``[randomization]``) must reach the reader.
"""

from __future__ import annotations

import re
from typing import Any

import pytest
import typer.main
from typer.testing import CliRunner

from swarmctl.cli import app

_COMMAND = typer.main.get_command(app)
_NAMES = sorted(_COMMAND.commands)  # type: ignore[attr-defined]
# A bracketed lower-case word in a help text: a TOML table's name, for the reader.
_TABLE = re.compile(r"(?<![\\\w])\[([a-z_]+)\]")


def _raw_help(cmd: Any) -> str:
    parts = [cmd.help or ""]
    parts += [getattr(p, "help", None) or "" for p in cmd.params]
    return "\n".join(parts)


@pytest.mark.parametrize("name", _NAMES)
def test_help_renders_and_keeps_bracketed_table_names(name: str) -> None:
    result = CliRunner().invoke(app, [name, "--help"], env={"COLUMNS": "200"})
    assert result.exit_code == 0, result.output
    cmd = _COMMAND.commands[name]  # type: ignore[attr-defined]
    raw = _raw_help(cmd).replace("\\[", "[")
    for table in _TABLE.findall(raw):
        assert f"[{table}]" in result.output, f"swarmctl {name} --help lost [{table}]"


def test_finetune_help_names_the_evaders_table() -> None:
    result = CliRunner().invoke(app, ["finetune", "--help"], env={"COLUMNS": "200"})
    assert result.exit_code == 0
    assert "an [evaders] table" in result.output
