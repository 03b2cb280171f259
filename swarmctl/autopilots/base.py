"""What every autopilot profile tells the bridge."""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

__all__ = [
    "MAV_MODE_FLAG_CUSTOM_MODE_ENABLED",
    "MAV_MODE_FLAG_SAFETY_ARMED",
    "Autopilot",
    "ModeCommand",
]

MAV_MODE_FLAG_CUSTOM_MODE_ENABLED = 1
MAV_MODE_FLAG_SAFETY_ARMED = 128


@dataclass(frozen=True)
class ModeCommand:
    """MAV_CMD_DO_SET_MODE parameters and the heartbeat ``custom_mode`` that confirms it."""

    name: str
    param1_base_mode: float
    param2: float
    param3: float
    custom_mode: int


class Autopilot:
    """A vehicle's protocol profile; subclasses fill in the numbers."""

    name: ClassVar[str] = "generic"
    #: Parameter holding the normalised collective thrust that hovers.
    hover_param: ClassVar[str] = ""
    #: Its names, newest first (names change between releases).
    hover_params: ClassVar[tuple[str, ...]] = ()
    #: The tilt limit's names, newest first, each with its factor to degrees.
    tilt_params: ClassVar[tuple[tuple[str, float], ...]] = ()
    #: Whether the autopilot divides an attitude setpoint's thrust by cos(tilt) itself
    #: (empty: it never does).
    angle_boost_params: ClassVar[tuple[str, ...]] = ()

    def offboard_mode(self) -> ModeCommand:
        raise NotImplementedError

    def hold_mode(self) -> ModeCommand:
        raise NotImplementedError

    def mode_name(self, custom_mode: int) -> str:
        raise NotImplementedError

    def is_offboard(self, custom_mode: int) -> bool:
        """True in a mode where the vehicle follows SET_ATTITUDE_TARGET."""
        raise NotImplementedError

    def is_hold(self, custom_mode: int) -> bool:
        return custom_mode == self.hold_mode().custom_mode

    def takeoff_first_mode(self) -> ModeCommand | None:
        """The mode MAV_CMD_NAV_TAKEOFF needs the vehicle in (None: any)."""
        return None

    def takeoff_params(self, alt_amsl_m: float, alt_above_home_m: float) -> tuple[float, ...]:
        """MAV_CMD_NAV_TAKEOFF's seven parameters for a take-off to that altitude."""
        raise NotImplementedError

    @staticmethod
    def is_armed(base_mode: int) -> bool:
        return bool(base_mode & MAV_MODE_FLAG_SAFETY_ARMED)
