"""The pursuit world and the mock SITL that flies it over MAVLink.

Everything that defines the world lives here once: scenarios, the thrust-vector point
mass, the evader strategy and the capture rules (``world``), and the MAVLink vehicle
emulator built on top of them (``mavlink``). The training env, the mock SITL and the live
bridge all call these same functions.
"""

from sitl_mock.errors import ScenarioError, SitlMockError
from sitl_mock.scenario import Scenario, builtin_scenarios, load_scenario
from sitl_mock.world import BatchedWorld, Outcome, StepResult, TeamState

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
