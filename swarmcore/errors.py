"""Exceptions of the world package: one small hierarchy, data as attributes."""

from __future__ import annotations

from pathlib import Path


class CoreError(Exception):
    """Base class of every error raised by ``swarmcore``."""


class ScenarioError(CoreError):
    """A scenario could not be found, parsed or validated.

    ``source`` is the file (or built-in name) and ``problems`` one line per problem,
    each naming the field, so a user can fix a hand-written TOML file without guessing.
    """

    def __init__(self, source: str | Path, problems: list[str]) -> None:
        self.source = str(source)
        self.problems = list(problems)
        lines = "\n".join(f"  - {p}" for p in self.problems)
        super().__init__(f"invalid scenario {self.source}:\n{lines}")
