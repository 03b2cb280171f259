"""PX4: custom modes pack ``main << 16 | sub << 24``; attitude setpoints in OFFBOARD.

OFFBOARD (main 6) is entered only while a setpoint stream is alive (PX4 wants > 2 Hz
before the switch and falls back when it stops), which is why the bridge streams first.
Hold is AUTO.LOITER (main 4, sub 3). Hover thrust: MPC_THR_HOVER; tilt limit:
MPC_TILTMAX_AIR (degrees). MAV_CMD_NAV_TAKEOFF
(armed, landed) enters AUTO.TAKEOFF and climbs to param7, an AMSL altitude, then holds
in AUTO.LOITER; position setpoints are flown in OFFBOARD.
"""

from __future__ import annotations

import math
from typing import ClassVar

from swarmctl.autopilots.base import MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, Autopilot, ModeCommand

__all__ = ["PX4_MAIN_MODES", "Px4", "px4_custom_mode"]

PX4_MAIN_MODES = {
    1: "MANUAL",
    2: "ALTCTL",
    3: "POSCTL",
    4: "AUTO",
    5: "ACRO",
    6: "OFFBOARD",
    7: "STABILIZED",
    8: "RATTITUDE",
}
PX4_AUTO_SUB_MODES = {
    1: "READY",
    2: "TAKEOFF",
    3: "LOITER",
    4: "MISSION",
    5: "RTL",
    6: "LAND",
    8: "FOLLOW",
    9: "PRECLAND",
}
MAIN_OFFBOARD = 6
MAIN_AUTO = 4
SUB_AUTO_LOITER = 3
SUB_AUTO_TAKEOFF = 2


def px4_custom_mode(main: int, sub: int = 0) -> int:
    return (main << 16) | (sub << 24)


class Px4(Autopilot):
    name: ClassVar[str] = "px4"
    hover_param: ClassVar[str] = "MPC_THR_HOVER"
    hover_params: ClassVar[tuple[str, ...]] = ("MPC_THR_HOVER",)
    tilt_params: ClassVar[tuple[tuple[str, float], ...]] = (("MPC_TILTMAX_AIR", 1.0),)

    def _mode(self, name: str, main: int, sub: int = 0) -> ModeCommand:
        return ModeCommand(
            name,
            float(MAV_MODE_FLAG_CUSTOM_MODE_ENABLED),
            float(main),
            float(sub),
            px4_custom_mode(main, sub),
        )

    def offboard_mode(self) -> ModeCommand:
        return self._mode("OFFBOARD", MAIN_OFFBOARD)

    def hold_mode(self) -> ModeCommand:
        return self._mode("AUTO.LOITER", MAIN_AUTO, SUB_AUTO_LOITER)

    def takeoff_mode(self) -> ModeCommand:
        return self._mode("AUTO.TAKEOFF", MAIN_AUTO, SUB_AUTO_TAKEOFF)

    def takeoff_params(self, alt_amsl_m: float, alt_above_home_m: float) -> tuple[float, ...]:
        # PX4 reads param7 as an AMSL altitude; NaN yaw / lat / lon: keep the current ones.
        nan = math.nan
        return (0.0, 0.0, 0.0, nan, nan, nan, float(alt_amsl_m))

    def mode_name(self, custom_mode: int) -> str:
        main = (custom_mode >> 16) & 0xFF
        sub = (custom_mode >> 24) & 0xFF
        name = PX4_MAIN_MODES.get(main, f"MAIN{main}")
        if main == MAIN_AUTO:
            return f"AUTO.{PX4_AUTO_SUB_MODES.get(sub, f'SUB{sub}')}"
        return name

    def is_offboard(self, custom_mode: int) -> bool:
        return (custom_mode >> 16) & 0xFF == MAIN_OFFBOARD

    def is_hold(self, custom_mode: int) -> bool:
        return (custom_mode >> 16) & 0xFF == MAIN_AUTO and (
            custom_mode >> 24
        ) & 0xFF == SUB_AUTO_LOITER
