"""The pursuit world and the mock SITL that flies it over MAVLink.

Everything that defines the world lives here once: scenarios, the thrust-vector point
mass, the evader strategy and the capture rules (``world``), and the MAVLink vehicle
emulator built on top of them (``mavlink``). The training env, the mock SITL and the live
bridge all call these same functions.

The names below are loaded on first use (PEP 562), so ``swarmctl --help`` and commands
that only read scenarios do not pay for importing torch.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from sitl_mock.errors import ScenarioError, SitlMockError
    from sitl_mock.scenario import Scenario, builtin_scenarios, load_scenario
    from sitl_mock.world import BatchedWorld, Outcome, StepResult, TeamState

_LAZY = {
    "ScenarioError": "sitl_mock.errors",
    "SitlMockError": "sitl_mock.errors",
    "Scenario": "sitl_mock.scenario",
    "builtin_scenarios": "sitl_mock.scenario",
    "load_scenario": "sitl_mock.scenario",
    "BatchedWorld": "sitl_mock.world",
    "Outcome": "sitl_mock.world",
    "StepResult": "sitl_mock.world",
    "TeamState": "sitl_mock.world",
}

__all__ = [
    "BatchedWorld",
    "Outcome",
    "Scenario",
    "ScenarioError",
    "SitlMockError",
    "StepResult",
    "TeamState",
    "builtin_scenarios",
    "load_scenario",
]


def __getattr__(name: str) -> Any:
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'sitl_mock' has no attribute {name!r}")
    return getattr(importlib.import_module(module), name)
