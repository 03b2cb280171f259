"""The domain core: what the mock, the policy and the ground station all need.

Scenarios (``scenario``), the thrust-vector point mass (``kinematics``), the evader
strategy (``evader``), the batched world and its capture rules (``world``), frames
(``frames``), the clock (``clock``), MAVLink 2 signing (``signing``) and the fault
description (``faults``) live here once. The training env, the mock SITL and the live
bridge call these same functions. Imports flow into this package, never out of it: it
imports neither ``sitl_mock``, ``policy`` nor ``swarmctl``.

The names below are loaded on first use (PEP 562), so ``swarmctl --help`` and commands
that only read scenarios do not pay for importing torch.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from swarmcore.errors import CoreError, ScenarioError
    from swarmcore.scenario import Scenario, builtin_scenarios, load_scenario
    from swarmcore.world import BatchedWorld, Outcome, StepResult, TeamState

_LAZY = {
    "ScenarioError": "swarmcore.errors",
    "CoreError": "swarmcore.errors",
    "Scenario": "swarmcore.scenario",
    "builtin_scenarios": "swarmcore.scenario",
    "load_scenario": "swarmcore.scenario",
    "BatchedWorld": "swarmcore.world",
    "Outcome": "swarmcore.world",
    "StepResult": "swarmcore.world",
    "TeamState": "swarmcore.world",
}

__all__ = [
    "BatchedWorld",
    "CoreError",
    "Outcome",
    "Scenario",
    "ScenarioError",
    "StepResult",
    "TeamState",
    "builtin_scenarios",
    "load_scenario",
]


def __getattr__(name: str) -> Any:
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'swarmcore' has no attribute {name!r}")
    return getattr(importlib.import_module(module), name)
