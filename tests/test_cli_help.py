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

from swarmctl.cli import app, reflow_help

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


def test_help_paragraphs_are_reflowed_for_the_terminal() -> None:
    """Typer keeps a docstring's line breaks, so lines written for the source's width came
    out ragged at 80 columns: each paragraph is one line for the terminal to wrap, a list
    item keeps its own, paragraphs keep their blank line."""
    doc = """First line.

        One paragraph
        over two lines.
        - an item
        - another

        Next paragraph."""
    assert reflow_help(doc) == (
        "First line.\n\nOne paragraph over two lines.\n- an item\n- another\n\nNext paragraph."
    )
    for name in _NAMES:
        help_text = _COMMAND.commands[name].help or ""  # type: ignore[attr-defined]
        for para in help_text.split("\n\n"):
            for line in para.splitlines()[1:]:
                assert line.lstrip().startswith(("-", "*")), (name, line)


def test_finetune_help_wraps_at_80_columns() -> None:
    result = CliRunner().invoke(app, ["finetune", "--help"], env={"COLUMNS": "80"})
    assert result.exit_code == 0
    text = result.output.split("Options")[0]
    # The description's lines fill the width: none but a paragraph's last is short.
    lines = [ln.strip() for ln in text.splitlines()]
    assert "objective in seconds holds success and speed" in " ".join(lines)
    for para in " \n".join(lines).split("\n \n"):
        body = [ln for ln in para.splitlines() if ln.strip()]
        assert all(len(ln) > 50 for ln in body[:-1]), body
