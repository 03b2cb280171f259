"""The mock SITL: every vehicle of a scenario as a MAVLink 2 system that real clients
(MAVSDK, pymavlink's mavutil, MAVProxy, QGroundControl) accept.

- ``sitl``: :class:`MockSitl`, the runner (links, world stepping, telemetry schedule);
- ``vehicle``: the protocol every simulated system shares (commands, parameters, PING,
  TIMESYNC), and the evader;
- ``pursuer``: the autopilot's state machine (modes, arming, take-off, setpoints,
  failsafes) of a PX4 / ArduPilot multicopter;
- ``physics``: the autopilot's controllers, from its demands to the world's actions;
- ``streams``: which messages a vehicle streams at what rate (SET_MESSAGE_INTERVAL);
- ``autopilots``: the per-autopilot tables (modes, parameters, refusals);
- ``telemetry``: messages built from the world, frames converted at this boundary;
- ``endpoints``: asyncio UDP sockets that count and drop bad input;
- ``params``: the parameter store and its wire encoding;
- ``faults``: :class:`FaultConfig`, the faults the mock injects (loss, latency, dead
  links, refused modes, GPS glitches, telemetry rate drops).
Signing lives in ``swarmcore.signing`` (shared with the bridge).
"""

from sitl_mock.mavlink.autopilots import ARDUPILOT, PX4, AutopilotProfile, FlightMode, ModeKind
from sitl_mock.mavlink.errors import SitlConfigError, SitlError
from sitl_mock.mavlink.faults import FaultConfig, GpsGlitch, KillWindow
from sitl_mock.mavlink.pursuer import PursuerVehicle
from sitl_mock.mavlink.sitl import (
    DEFAULT_EVADER_RATES_HZ,
    DEFAULT_PURSUER_RATES_HZ,
    EVADER_SYSID_BASE,
    MockSitl,
)
from sitl_mock.mavlink.vehicle import EvaderVehicle

__all__ = [
    "ARDUPILOT",
    "DEFAULT_EVADER_RATES_HZ",
    "DEFAULT_PURSUER_RATES_HZ",
    "EVADER_SYSID_BASE",
    "PX4",
    "AutopilotProfile",
    "EvaderVehicle",
    "FaultConfig",
    "FlightMode",
    "GpsGlitch",
    "KillWindow",
    "MockSitl",
    "ModeKind",
    "PursuerVehicle",
    "SitlConfigError",
    "SitlError",
]
