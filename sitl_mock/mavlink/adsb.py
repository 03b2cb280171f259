"""Evaders seen only through ADS-B: ADSB_VEHICLE reports relayed by a receiver.

A real intruder does not talk MAVLink to the ground station. With ``MockSitl(adsb=True)``
an evader sends no HEARTBEAT, GLOBAL_POSITION_INT or ATTITUDE of its own; instead the
ADS-B receiver on board pursuer 1 reports it as ADSB_VEHICLE, under pursuer 1's system
id and sequence on pursuer 1's links, as PX4 and ArduPilot forward what a uAvionix ping
hears. Evader j is ICAO address ``ADSB_ICAO_BASE + j`` (a block of ICAO's own, no
country's), callsign ``EVDR<j+1>``.

The report holds what a 1090ES transponder broadcasts, quantised as ADSB_VEHICLE does:
position (1e-7 deg), geometric altitude (mm, the snapshot's MSL altitude), course over
ground (cdeg) and ground speed (cm/s), vertical speed (cm/s up), ``tslc`` 0 (the
receiver hears it now), and the SIMULATED flag (honest: these aircraft do not exist).
"""

from __future__ import annotations

import math
from collections.abc import Mapping

from sitl_mock.mavlink.dialect import mavlink
from sitl_mock.mavlink.telemetry import Snapshot
from sitl_mock.mavlink.vehicle import EvaderVehicle
from swarmcore.ids import ADSB_ICAO_BASE

__all__ = ["ADSB_ICAO_BASE", "DEFAULT_ADSB_RATE_HZ", "AdsbEvader", "adsb_vehicle"]

#: 1090ES airborne position and velocity squitters each go out at 2 Hz.
DEFAULT_ADSB_RATE_HZ = 2.0
FLAGS = (
    mavlink.ADSB_FLAGS_VALID_COORDS
    | mavlink.ADSB_FLAGS_VALID_ALTITUDE
    | mavlink.ADSB_FLAGS_VALID_HEADING
    | mavlink.ADSB_FLAGS_VALID_VELOCITY
    | mavlink.ADSB_FLAGS_VALID_CALLSIGN
    | mavlink.ADSB_FLAGS_VERTICAL_VELOCITY_VALID
    | mavlink.ADSB_FLAGS_SIMULATED
)


def adsb_vehicle(s: Snapshot, icao: int, callsign: str) -> mavlink.MAVLink_message:
    """The ADSB_VEHICLE a receiver reports for an aircraft in state ``s``."""
    ve, vn, vu = s.vel_enu_m_s
    course_cdeg = round(math.degrees(math.atan2(ve, vn)) * 100.0) % 36000
    return mavlink.MAVLink_adsb_vehicle_message(
        icao,
        round(s.lat_deg * 1e7),
        round(s.lon_deg * 1e7),
        mavlink.ADSB_ALTITUDE_TYPE_GEOMETRIC,
        round(s.alt_m * 1000.0),
        course_cdeg,
        min(65535, round(math.hypot(ve, vn) * 100.0)),
        max(-32768, min(32767, round(vu * 100.0))),
        callsign.encode("ascii")[:8],
        mavlink.ADSB_EMITTER_TYPE_UAV,
        0,
        FLAGS,
        0,
    )


class AdsbEvader(EvaderVehicle):
    """An evader whose only output is ADSB_VEHICLE, at ``rate_hz``, through a receiver.

    :class:`~sitl_mock.mavlink.MockSitl` gives it the receiver's (pursuer 1's) encoder
    and outputs, so its reports leave under that system id on that vehicle's links.
    """

    def __init__(self, system_id: int, index: int, rate_hz: float) -> None:
        rates: Mapping[int, float] = {mavlink.MAVLINK_MSG_ID_ADSB_VEHICLE: rate_hz}
        super().__init__(system_id, index, rates)
        self.icao = ADSB_ICAO_BASE + index
        self.callsign = f"EVDR{index + 1}"

    def stream_message(self, msg_id: int, t_s: float) -> mavlink.MAVLink_message | None:
        snap = self.reported or self.snapshot
        if msg_id != mavlink.MAVLINK_MSG_ID_ADSB_VEHICLE or snap is None:
            return None
        return adsb_vehicle(snap, self.icao, self.callsign)
