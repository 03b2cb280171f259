"""Autopilot differences (mode numbers, hover-thrust parameter, preparation), one module
each, chosen by the heartbeat's ``autopilot`` field."""

from __future__ import annotations

from swarmctl.autopilots.ardupilot import ArduPilotCopter
from swarmctl.autopilots.base import Autopilot, ModeCommand
from swarmctl.autopilots.px4 import Px4

__all__ = ["ArduPilotCopter", "Autopilot", "ModeCommand", "Px4", "autopilot_for"]

MAV_AUTOPILOT_ARDUPILOTMEGA = 3
MAV_AUTOPILOT_PX4 = 12


def autopilot_for(mav_autopilot: int) -> Autopilot | None:
    """The profile for a heartbeat's ``autopilot`` value; None for one we cannot fly."""
    if mav_autopilot == MAV_AUTOPILOT_PX4:
        return Px4()
    if mav_autopilot == MAV_AUTOPILOT_ARDUPILOTMEGA:
        return ArduPilotCopter()
    return None
