"""Targets tracked from ADS-B: ADSB_VEHICLE reports in, target states in the telemetry store.

A real intruder sends no MAVLink of its own; a ground station sees it as ADSB_VEHICLE,
relayed by a pursuer's ADS-B receiver (PX4 and ArduPilot forward what a uAvionix ping
or similar hears, under the autopilot's own system id) or by a ground receiver with a
system id of its own. :class:`AdsbTracker` maps each target of the scenario to an ICAO
address and fills that target's slot of the :class:`~swarmctl.telemetry.TelemetryStore`,
the very slots a target tracked from its own GLOBAL_POSITION_INT fills: the controller,
the capture rule and staleness see no difference.

ADSB_VEHICLE, as MAVLink's common.xml defines it: ``lat``/``lon`` in 1e-7 degrees,
``altitude`` in mm above mean sea level (``altitude_type`` GEOMETRIC: GNSS, or
PRESSURE_QNH: barometric with the local QNH; both read as MSL here, the QNH one being
off by the atmosphere's deviation from standard, typically tens of metres),
``heading`` the course over ground in centidegrees clockwise from north,
``hor_velocity`` the ground speed in cm/s, ``ver_velocity`` cm/s up-positive, ``tslc``
the whole seconds since the receiver last heard the aircraft. ``flags`` says which
fields are valid: without VALID_COORDS and VALID_ALTITUDE a report carries no usable
position and is skipped; without VALID_HEADING and VALID_VELOCITY (or
VERTICAL_VELOCITY_VALID) that part of the velocity is taken from the displacement since
the previous report of the same aircraft (zero when there is none within
``DERIVE_WINDOW_S``). A report is dated ``now - tslc``; an older report than the one
stored (the same aircraft relayed by two receivers) is dropped, so staleness works as
for telemetry: ``stale_after_s`` after the newest report.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Any

from swarmcore.frames import geodetic_to_enu
from swarmcore.ids import ADSB_ICAO_BASE as ADSB_MOCK_ICAO_BASE
from swarmcore.scenario import OriginConfig
from swarmctl.link import mavlink2
from swarmctl.mavtypes import AdsbVehicle
from swarmctl.telemetry import TelemetryStore

__all__ = [
    "ADSB_MOCK_ICAO_BASE",
    "AdsbDecodeError",
    "AdsbFix",
    "AdsbStats",
    "AdsbTracker",
    "decode_adsb_vehicle",
    "format_icao",
    "mock_icao",
    "parse_icao_list",
]

log = logging.getLogger(__name__)

ICAO_MAX = 0xFFFFFF
#: Velocity from displacement only over this gap between reports (simulated seconds).
DERIVE_WINDOW_S = 3.0
_ALT_TYPES = (mavlink2.ADSB_ALTITUDE_TYPE_PRESSURE_QNH, mavlink2.ADSB_ALTITUDE_TYPE_GEOMETRIC)
_POSITION = mavlink2.ADSB_FLAGS_VALID_COORDS | mavlink2.ADSB_FLAGS_VALID_ALTITUDE
_HORIZONTAL = mavlink2.ADSB_FLAGS_VALID_HEADING | mavlink2.ADSB_FLAGS_VALID_VELOCITY


class AdsbDecodeError(ValueError):
    """An ADSB_VEHICLE report that claims valid fields holding impossible values."""


@dataclass(frozen=True)
class AdsbFix:
    """One decoded report, in the scenario's ENU frame; None where the flags say invalid."""

    icao: int
    pos_enu_m: tuple[float, float, float] | None
    vel_en_m_s: tuple[float, float] | None  # from course over ground and ground speed
    vel_u_m_s: float | None
    age_s: float  # tslc: how old the receiver's data is
    callsign: str | None
    simulated: bool


def mock_icao(n_targets: int) -> list[int]:
    """The mock SITL's ICAO addresses of its evaders, in scenario order (the default
    mapping of ``--targets adsb``: target 101 + j is the mock's evader j)."""
    return [ADSB_MOCK_ICAO_BASE + j for j in range(n_targets)]


def format_icao(icao: int) -> str:
    return f"{icao:06X}"


def parse_icao_list(text: str, what: str = "ICAO addresses") -> list[int]:
    """``"F00000,4840D6"`` (hex, as ICAO addresses are written) -> ints, 24 bit, no repeats."""
    out: list[int] = []
    for part in text.split(","):
        part = part.strip()
        if not part:
            continue
        digits = part[2:] if part.lower().startswith("0x") else part
        try:
            icao = int(digits, 16)
        except ValueError:
            raise ValueError(f"{what}: {part!r} is not a hexadecimal ICAO address") from None
        if not 0 < icao <= ICAO_MAX:
            raise ValueError(f"{what}: {part!r} is not a 24-bit ICAO address (1..FFFFFF)")
        if icao in out:
            raise ValueError(f"{what}: {format_icao(icao)} is listed twice")
        out.append(icao)
    if not out:
        raise ValueError(f"{what}: no ICAO address given")
    return out


def _text(raw: Any) -> str:
    if isinstance(raw, bytes):
        raw = raw.decode("ascii", "replace")
    return str(raw).rstrip("\x00").strip()


def decode_adsb_vehicle(msg: AdsbVehicle, origin: OriginConfig) -> AdsbFix:
    """ADSB_VEHICLE -> :class:`AdsbFix` in ``origin``'s ENU frame (AdsbDecodeError if absurd)."""
    flags = int(msg.flags)
    pos: tuple[float, float, float] | None = None
    if flags & _POSITION == _POSITION:
        lat_deg, lon_deg = msg.lat * 1e-7, msg.lon * 1e-7
        if not (-90.0 <= lat_deg <= 90.0 and -180.0 <= lon_deg <= 180.0):
            raise AdsbDecodeError(f"lat/lon {lat_deg}, {lon_deg} out of range")
        if msg.altitude_type not in _ALT_TYPES:
            raise AdsbDecodeError(f"altitude_type {msg.altitude_type} is not QNH or geometric")
        pos = geodetic_to_enu(lat_deg, lon_deg, msg.altitude * 1e-3, origin)
    vel_en: tuple[float, float] | None = None
    if flags & _HORIZONTAL == _HORIZONTAL:
        if not 0 <= msg.heading < 36000:
            raise AdsbDecodeError(f"heading {msg.heading} cdeg is not in 0..35999")
        course = math.radians(msg.heading * 0.01)
        speed = msg.hor_velocity * 0.01
        vel_en = (speed * math.sin(course), speed * math.cos(course))
    vel_u = msg.ver_velocity * 0.01 if flags & mavlink2.ADSB_FLAGS_VERTICAL_VELOCITY_VALID else None
    return AdsbFix(
        icao=int(msg.ICAO_address),
        pos_enu_m=pos,
        vel_en_m_s=vel_en,
        vel_u_m_s=vel_u,
        age_s=float(msg.tslc),
        callsign=_text(msg.callsign) if flags & mavlink2.ADSB_FLAGS_VALID_CALLSIGN else None,
        simulated=bool(flags & mavlink2.ADSB_FLAGS_SIMULATED),
    )


@dataclass
class AdsbStats:
    reports: int = 0  # ADSB_VEHICLE accepted from a receiver
    used: int = 0  # stored as a target's state
    other_traffic: int = 0  # an ICAO address that is no target (an airliner overhead)
    no_position: int = 0  # VALID_COORDS or VALID_ALTITUDE clear
    older: int = 0  # older than the stored report of that aircraft
    rejected: int = 0  # absurd values (decode or the store's plausibility limits)
    derived_velocity: int = 0  # some velocity taken from displacement (flags invalid)

    def as_dict(self) -> dict[str, int]:
        return dict(self.__dict__)


class AdsbTracker:
    """ICAO address -> target slot; feeds the telemetry store from ADSB_VEHICLE.

    ``icao_by_target``: target system id (the slot's label, 101.. by default) -> ICAO
    address. ``receivers``: system ids other than the pursuers whose ADSB_VEHICLE is
    trusted (a ground receiver); every bound pursuer's is (see :class:`Registry`).
    """

    def __init__(
        self,
        store: TelemetryStore,
        icao_by_target: Mapping[int, int],
        *,
        receivers: Iterable[int] = (),
    ) -> None:
        unknown = sorted(set(icao_by_target) - set(store.target_ids))
        if unknown:
            raise ValueError(f"ADS-B targets {unknown} are not targets of the telemetry store")
        icaos = list(icao_by_target.values())
        if len(set(icaos)) != len(icaos):
            raise ValueError("ADS-B targets: an ICAO address is given to two targets")
        for icao in icaos:
            if not 0 < icao <= ICAO_MAX:
                raise ValueError(f"ADS-B targets: {icao:#x} is not a 24-bit ICAO address")
        self.store = store
        self.icao_by_target = dict(icao_by_target)
        self.target_by_icao = {icao: t for t, icao in icao_by_target.items()}
        self.receivers = set(receivers)
        self.stats = AdsbStats()
        self.callsigns: dict[int, str] = {}
        # target id -> (t_fix_s, pos_enu_m) of the newest stored report
        self._last: dict[int, tuple[float, tuple[float, float, float]]] = {}
        self._other_seen: set[int] = set()

    @property
    def target_ids(self) -> list[int]:
        return list(self.icao_by_target)

    def describe(self) -> str:
        return ", ".join(f"{t}=ICAO {format_icao(i)}" for t, i in self.icao_by_target.items())

    def missing(self) -> list[int]:
        """Targets never reported yet."""
        return [t for t in self.icao_by_target if not self.store.has_position(t)]

    def _reject(self, icao: int, why: str) -> bool:
        self.stats.rejected += 1
        if self.stats.rejected <= 10 or self.stats.rejected % 1000 == 0:
            log.warning(
                "ADS-B %s: report rejected (%s); %d so far",
                format_icao(icao),
                why,
                self.stats.rejected,
            )
        return False

    def handle(self, msg: AdsbVehicle, now_s: float) -> bool:
        """Store one ADSB_VEHICLE; False when it was not used (and why is counted)."""
        st = self.stats
        st.reports += 1
        icao = int(msg.ICAO_address)
        target = self.target_by_icao.get(icao)
        if target is None:
            st.other_traffic += 1
            if icao not in self._other_seen and len(self._other_seen) < 1000:
                self._other_seen.add(icao)
                log.info("ADS-B %s: traffic that is no target (ignored)", format_icao(icao))
            return False
        try:
            fix = decode_adsb_vehicle(msg, self.store.origin)
        except AdsbDecodeError as exc:
            return self._reject(icao, str(exc))
        if fix.pos_enu_m is None:
            st.no_position += 1
            return False
        t_fix = now_s - fix.age_s
        last = self._last.get(target)
        if last is not None and t_fix < last[0]:
            st.older += 1
            return False
        e, n, u = fix.pos_enu_m
        ve_vn, vu = fix.vel_en_m_s, fix.vel_u_m_s
        if ve_vn is None or vu is None:
            st.derived_velocity += 1
            d = (0.0, 0.0, 0.0)
            if last is not None and 0.05 <= t_fix - last[0] <= DERIVE_WINDOW_S:
                dt = t_fix - last[0]
                d = ((e - last[1][0]) / dt, (n - last[1][1]) / dt, (u - last[1][2]) / dt)
            if ve_vn is None:
                ve_vn = (d[0], d[1])
            if vu is None:
                vu = d[2]
        why = self.store.set_position(target, (e, n, u), (ve_vn[0], ve_vn[1], vu), t_fix)
        if why is not None:
            return self._reject(icao, why)
        self._last[target] = (t_fix, (e, n, u))
        if fix.callsign:
            self.callsigns[target] = fix.callsign
        st.used += 1
        return True
