"""Policy specs as users write them (``heuristic``, ``intercept``, ``course``, ``brnn``,
``maddpg``, a file path) resolved to :class:`~policy.base.Policy` objects for one
scenario."""

from __future__ import annotations

from policy.base import Policy
from policy.heuristic import HeuristicPursuer, InterceptPursuer
from swarmcore.scenario import Scenario

__all__ = ["PolicySpecError", "resolve_policy"]


class PolicySpecError(ValueError):
    """A policy spec names nothing that can fly this scenario."""


def resolve_policy(spec: str, scenario: Scenario) -> Policy:
    """The policy ``spec`` names, ready to act in ``scenario``."""
    if spec == "heuristic":
        return HeuristicPursuer(scenario)
    if spec == "intercept":
        return InterceptPursuer(scenario)
    if spec == "course":
        from policy.course import CoursePursuer

        return CoursePursuer(scenario)
    # Learned policies: the checkpoint shipped for the scenario, or a checkpoint path.
    from pathlib import Path

    from policy.errors import CheckpointError
    from policy.learned import load_policy, shipped_checkpoint

    name = None
    if spec in ("brnn", "maddpg"):
        path = shipped_checkpoint(spec, scenario.name)
        name = spec  # the paper's figures are keyed by it
        if path is None:
            raise PolicySpecError(f"no {spec} checkpoint is shipped for scenario {scenario.name!r}")
    elif spec.endswith(".safetensors") or Path(spec).is_file():
        path = Path(spec)
    else:
        raise PolicySpecError(
            f"unknown policy {spec!r}: expected heuristic, intercept, course, brnn, maddpg "
            "or a .safetensors path"
        )
    try:
        return load_policy(path, scenario, name=name)
    except CheckpointError as exc:
        raise PolicySpecError(str(exc)) from exc
