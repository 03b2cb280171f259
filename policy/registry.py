"""Policy specs as users write them (``heuristic``, ``brnn``, ``maddpg``, a file path)
resolved to :class:`~policy.base.Policy` objects for one scenario."""

from __future__ import annotations

from policy.base import Policy
from policy.heuristic import HeuristicPursuer
from sitl_mock.scenario import Scenario

__all__ = ["PolicySpecError", "resolve_policy"]


class PolicySpecError(ValueError):
    """A policy spec names nothing that can fly this scenario."""


def resolve_policy(spec: str, scenario: Scenario) -> Policy:
    """The policy ``spec`` names, ready to act in ``scenario``."""
    if spec == "heuristic":
        return HeuristicPursuer(scenario)
    raise PolicySpecError(f"unknown policy {spec!r}: expected heuristic")
