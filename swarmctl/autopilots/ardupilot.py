"""ArduPilot Copter: plain mode numbers; attitude setpoints in GUIDED and GUIDED_NOGPS.

Copter reads SET_ATTITUDE_TARGET ``thrust`` as a climb rate unless GUID_OPTIONS bit 3
(value 8) is set, so the bridge sets and verifies that bit before engaging, or refuses.
GUID_TIMEOUT (3 s by default) is its setpoint-loss timeout. Hold is LOITER (BRAKE is
the alternative without a position estimate). Hover thrust: MOT_THST_HOVER; tilt limit:
ATC_ANGLE_MAX (degrees, 4.7 and later), else ANGLE_MAX (centi-degrees). Take-off:
GUIDED, arm, MAV_CMD_NAV_TAKEOFF with param7 in metres above home; position setpoints
(SET_POSITION_TARGET_GLOBAL_INT) are flown in GUIDED.
"""

from __future__ import annotations

from typing import ClassVar

from swarmctl.autopilots.base import MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, Autopilot, ModeCommand

__all__ = ["COPTER_MODES", "GUID_OPTIONS_THRUST_AS_THRUST", "ArduPilotCopter"]

COPTER_MODES = {
    0: "STABILIZE",
    1: "ACRO",
    2: "ALT_HOLD",
    3: "AUTO",
    4: "GUIDED",
    5: "LOITER",
    6: "RTL",
    7: "CIRCLE",
    9: "LAND",
    16: "POSHOLD",
    17: "BRAKE",
    20: "GUIDED_NOGPS",
}
GUIDED = 4
LOITER = 5
BRAKE = 17
GUIDED_NOGPS = 20
#: GUID_OPTIONS bit 3: SET_ATTITUDE_TARGET thrust is thrust, not a climb rate.
GUID_OPTIONS_THRUST_AS_THRUST = 8


class ArduPilotCopter(Autopilot):
    name: ClassVar[str] = "ardupilot"
    hover_param: ClassVar[str] = "MOT_THST_HOVER"
    hover_params: ClassVar[tuple[str, ...]] = ("MOT_THST_HOVER",)
    # Copter 4.7 (2025) renamed ANGLE_MAX (centi-degrees) to ATC_ANGLE_MAX (degrees).
    tilt_params: ClassVar[tuple[tuple[str, float], ...]] = (
        ("ATC_ANGLE_MAX", 1.0),
        ("ANGLE_MAX", 0.01),
    )
    options_param: ClassVar[str] = "GUID_OPTIONS"
    # GUIDED's angle control calls set_throttle_out(thrust, apply_angle_boost=true):
    # with ATC_ANGLE_BOOST on (default 1) the thrust is divided by cos(target tilt).
    angle_boost_params: ClassVar[tuple[str, ...]] = ("ATC_ANGLE_BOOST",)

    def _mode(self, number: int) -> ModeCommand:
        return ModeCommand(
            COPTER_MODES[number],
            float(MAV_MODE_FLAG_CUSTOM_MODE_ENABLED),
            float(number),
            0.0,
            number,
        )

    def offboard_mode(self) -> ModeCommand:
        # GUIDED rather than GUIDED_NOGPS: the engagement needs positions anyway.
        return self._mode(GUIDED)

    def hold_mode(self) -> ModeCommand:
        return self._mode(LOITER)

    def takeoff_first_mode(self) -> ModeCommand | None:
        # Copter takes MAV_CMD_NAV_TAKEOFF in GUIDED (armed, landed) and holds there.
        return self._mode(GUIDED)

    def takeoff_params(self, alt_amsl_m: float, alt_above_home_m: float) -> tuple[float, ...]:
        # Copter reads param7 as metres above home.
        return (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, float(alt_above_home_m))

    def mode_name(self, custom_mode: int) -> str:
        return COPTER_MODES.get(custom_mode, f"MODE{custom_mode}")

    def is_offboard(self, custom_mode: int) -> bool:
        return custom_mode in (GUIDED, GUIDED_NOGPS)

    def is_hold(self, custom_mode: int) -> bool:
        return custom_mode in (LOITER, BRAKE)
