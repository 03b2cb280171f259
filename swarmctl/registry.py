"""The vehicle registry: who is who, keyed by MAVLink system id.

The first heartbeat from an autopilot binds its system id to the link and address it
came from; later packets claiming that id from another address are dropped and counted
(a second vehicle misconfigured with the same id, or a spoof). The heartbeat's
``autopilot`` field picks the protocol profile (PX4 or ArduPilot). Which ids are
pursuers and which are targets comes from the scenario (pursuers 1..N, targets 101..,
as the mock numbers them) or from the operator (``--pursuers 2,3,4 --targets 101``).

Inbound messages go through a dispatch table keyed by message type; types the bridge
does not use map to a no-op.

Targets tracked by ADS-B (:class:`~swarmctl.adsb.AdsbTracker`) have no system id of
their own: their ids (101.. by default) only label the store's slots, they never bind,
and a MAVLink system that claims one is as unknown as any other. Their ADSB_VEHICLE
reports are taken from every bound pursuer (its onboard receiver) and from the
tracker's ``receivers`` (ground receivers, which need not send a heartbeat).
"""

from __future__ import annotations

import asyncio
import logging
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any, Literal, cast

from swarmcore.clock import Clock
from swarmcore.scenario import Scenario
from swarmctl.adsb import AdsbTracker
from swarmctl.autopilots import Autopilot, autopilot_for
from swarmctl.link import Address, MavLink
from swarmctl.mavtypes import (
    AdsbVehicle,
    CommandAck,
    EstimatorFlags,
    ExtendedSysState,
    Heartbeat,
    HomePosition,
    MavMessage,
    ParamValue,
    StatusText,
    SysStatus,
)
from swarmctl.telemetry import TelemetryStore

__all__ = ["Registry", "RegistryStats", "Vehicle", "default_roster", "parse_id_list"]

log = logging.getLogger(__name__)

Role = Literal["pursuer", "target"]
MAV_AUTOPILOT_INVALID = 8
TARGET_SYSID_BASE = 101


def default_roster(scenario: Scenario) -> tuple[list[int], list[int]]:
    """Pursuers 1..N and targets 101.., as the mock SITL numbers them."""
    return (
        list(range(1, scenario.n_pursuers + 1)),
        list(range(TARGET_SYSID_BASE, TARGET_SYSID_BASE + scenario.n_evaders)),
    )


def parse_id_list(text: str, what: str) -> list[int]:
    """``"2,3,4"`` -> [2, 3, 4]; each a MAVLink system id 1..254, no duplicates."""
    ids: list[int] = []
    for part in text.split(","):
        part = part.strip()
        if not part:
            continue
        if not part.isdigit() or not 1 <= int(part) <= 254:
            raise ValueError(f"{what}: {part!r} is not a system id (1..254)")
        if int(part) in ids:
            raise ValueError(f"{what}: system id {part} is listed twice")
        ids.append(int(part))
    if not ids:
        raise ValueError(f"{what}: no system id given")
    return ids


@dataclass
class Vehicle:
    """One bound vehicle: where to reach it and what its heartbeat last said."""

    sysid: int
    compid: int
    role: Role
    link: MavLink
    addr: Address
    autopilot: Autopilot | None
    mav_autopilot: int
    base_mode: int = 0
    custom_mode: int = 0
    system_status: int = 0
    t_heartbeat_s: float = 0.0
    hover_thrust: float | None = None
    tilt_max_deg: float | None = None  # ANGLE_MAX / ATC_ANGLE_MAX / MPC_TILTMAX_AIR
    released: bool = False  # a pilot took over: the bridge never commands it again
    landed_state: int = 0  # EXTENDED_SYS_STATE (MAV_LANDED_STATE; 0: never reported)
    #: messages received, by type (the stream manager measures rates from it)
    counts: dict[str, int] = field(default_factory=dict)
    #: EKF_STATUS_REPORT (ArduPilot) / ESTIMATOR_STATUS (PX4) flags; None: never reported
    ekf_flags: int | None = None
    #: SYS_STATUS (present, enabled, health) sensor bitmasks; None: never reported
    sensors: tuple[int, int, int] | None = None
    #: HOME_POSITION (lat, lon deg, alt m AMSL); None: not reported yet
    home: tuple[float, float, float] | None = None

    def send(self, msg: MavMessage) -> None:
        self.link.send(msg, self.addr)

    @property
    def armed(self) -> bool:
        return Autopilot.is_armed(self.base_mode)

    @property
    def mode_name(self) -> str:
        return (
            self.autopilot.mode_name(self.custom_mode) if self.autopilot else str(self.custom_mode)
        )


@dataclass
class RegistryStats:
    wrong_address: int = 0
    unknown_sysid: int = 0
    unsupported_autopilot: int = 0
    unknown_sysid_set: set[int] = field(default_factory=set)

    def as_dict(self) -> dict[str, Any]:
        return {
            "wrong_address": self.wrong_address,
            "unknown_sysid": self.unknown_sysid,
            "unsupported_autopilot": self.unsupported_autopilot,
            "unknown_sysids": sorted(self.unknown_sysid_set),
        }


#: ``on_mode(vehicle, old_custom_mode, new_custom_mode)`` after a heartbeat changed the mode.
ModeListener = Callable[[Vehicle, int, int], None]
#: messages stamped with the sender's ``time_boot_ms``
_STAMPED = frozenset(("ATTITUDE", "GLOBAL_POSITION_INT", "SYSTEM_TIME"))
#: ``on_bind(vehicle)`` on a vehicle's first heartbeat (stream requests start there).
BindListener = Callable[[Vehicle], None]


class Registry:
    """Binds system ids to addresses and routes each message to its consumer."""

    def __init__(
        self,
        pursuer_ids: Iterable[int],
        target_ids: Iterable[int],
        *,
        clock: Clock,
        telemetry: TelemetryStore,
        adsb: AdsbTracker | None = None,
    ) -> None:
        """``adsb``: the targets it maps are tracked from ADSB_VEHICLE, not telemetry."""
        self.pursuer_ids = list(pursuer_ids)
        self.target_ids = list(target_ids)
        overlap = set(self.pursuer_ids) & set(self.target_ids)
        if overlap:
            raise ValueError(f"system id(s) {sorted(overlap)} are both pursuer and target")
        self.adsb = adsb
        by_adsb = set(adsb.target_ids) if adsb is not None else set()
        self._roles: dict[int, Role] = {s: "pursuer" for s in self.pursuer_ids}
        self._roles.update({s: "target" for s in self.target_ids if s not in by_adsb})
        self.clock = clock
        self.telemetry = telemetry
        self.vehicles: dict[int, Vehicle] = {}
        self.stats = RegistryStats()
        self.mode_listeners: list[ModeListener] = []
        self.bind_listeners: list[BindListener] = []
        #: ``on_time(sysid, time_boot_ms)`` for every stamped message (the vehicle clock)
        self.time_listeners: list[Callable[[int, int], None]] = []
        self.changed = asyncio.Event()  # pulsed on every heartbeat, for waiters
        # Replies the command layer registered before sending.
        self.ack_waiters: dict[tuple[int, int], asyncio.Future[CommandAck]] = {}
        self.param_waiters: dict[tuple[int, str], list[asyncio.Future[ParamValue]]] = {}
        # Keyed by the message's type: each handler gets the protocol of its type.
        self._dispatch: dict[str, Callable[[Vehicle, Any], None]] = {
            "HEARTBEAT": self._on_heartbeat,
            "GLOBAL_POSITION_INT": self._on_telemetry,
            "ATTITUDE": self._on_telemetry,
            "COMMAND_ACK": self._on_ack,
            "PARAM_VALUE": self._on_param,
            "STATUSTEXT": self._on_statustext,
            "ADSB_VEHICLE": self._on_adsb,
            "EXTENDED_SYS_STATE": self._on_extended_sys_state,
            "EKF_STATUS_REPORT": self._on_estimator,
            "ESTIMATOR_STATUS": self._on_estimator,
            "SYS_STATUS": self._on_sys_status,
            "HOME_POSITION": self._on_home,
        }

    # ------------------------------------------------------------------ inbound
    def handle(self, msg: MavMessage, link: MavLink, addr: Address) -> None:
        """The link's message handler."""
        sysid = msg.get_srcSystem()
        role = self._roles.get(sysid)
        adsb = self.adsb
        if adsb is not None and sysid in adsb.receivers and role is None:
            if msg.get_type() == "ADSB_VEHICLE":
                adsb.handle(cast(AdsbVehicle, msg), self.clock.now())
            return  # a ground receiver: its other messages mean nothing to the bridge
        if role is None:
            if sysid not in self.stats.unknown_sysid_set and sysid != 255:
                log.warning("ignoring system id %d: neither a pursuer nor a target", sysid)
            self.stats.unknown_sysid += 1
            self.stats.unknown_sysid_set.add(sysid)
            return
        vehicle = self.vehicles.get(sysid)
        mtype = msg.get_type()
        if vehicle is None:
            if mtype != "HEARTBEAT":
                return  # only a heartbeat binds
            hb = cast(Heartbeat, msg)
            if role == "pursuer" and hb.autopilot == MAV_AUTOPILOT_INVALID:
                return  # a pursuer binds on its autopilot, not a camera or companion
            # A target's heartbeat may say MAV_AUTOPILOT_INVALID: a tracked intruder.
            vehicle = self._bind(hb, role, link, addr)
            if vehicle is None:
                return
            for bound in self.bind_listeners:
                bound(vehicle)
        elif vehicle.link is not link or vehicle.addr != addr:
            self.stats.wrong_address += 1
            link.stats.dropped += 1
            return
        if msg.get_srcComponent() != vehicle.compid and mtype == "HEARTBEAT":
            return  # a camera or gimbal of the same system: not the autopilot's mode
        vehicle.counts[mtype] = vehicle.counts.get(mtype, 0) + 1
        if self.time_listeners and mtype in _STAMPED:
            boot_ms = int(getattr(msg, "time_boot_ms", 0))
            for on_time in self.time_listeners:
                on_time(vehicle.sysid, boot_ms)
        handler = self._dispatch.get(mtype)
        if handler is not None:
            handler(vehicle, msg)

    def _bind(self, msg: Heartbeat, role: Role, link: MavLink, addr: Address) -> Vehicle | None:
        sysid = msg.get_srcSystem()
        profile = autopilot_for(msg.autopilot)
        if profile is None and role == "pursuer":
            self.stats.unsupported_autopilot += 1
            log.warning(
                "system id %d: autopilot type %d is neither PX4 nor ArduPilot", sysid, msg.autopilot
            )
        vehicle = Vehicle(
            sysid,
            msg.get_srcComponent(),
            role,
            link,
            addr,
            profile,
            msg.autopilot,
            base_mode=msg.base_mode,
            custom_mode=msg.custom_mode,
        )
        self.vehicles[sysid] = vehicle
        log.info(
            "bound %s %d (%s) at %s via %s",
            role,
            sysid,
            profile.name if profile else "?",
            addr,
            link.url,
        )
        return vehicle

    def _on_heartbeat(self, v: Vehicle, msg: Heartbeat) -> None:
        old = v.custom_mode
        v.base_mode = msg.base_mode
        v.custom_mode = msg.custom_mode
        v.system_status = msg.system_status
        v.t_heartbeat_s = self.clock.now()
        self.telemetry.on_heartbeat(v.sysid, v.t_heartbeat_s)
        if old != v.custom_mode:
            for listener in self.mode_listeners:
                listener(v, old, v.custom_mode)
        self.changed.set()
        self.changed = asyncio.Event()

    def _on_telemetry(self, v: Vehicle, msg: MavMessage) -> None:
        self.telemetry.handle(v.sysid, msg, self.clock.now())

    def _on_ack(self, v: Vehicle, msg: CommandAck) -> None:
        fut = self.ack_waiters.get((v.sysid, msg.command))
        if fut is not None and not fut.done():
            fut.set_result(msg)

    def _on_param(self, v: Vehicle, msg: ParamValue) -> None:
        name = msg.param_id
        if isinstance(name, bytes):
            name = name.decode("ascii", "replace")
        name = name.rstrip("\x00")
        for fut in self.param_waiters.pop((v.sysid, name), []):
            if not fut.done():
                fut.set_result(msg)

    def _on_extended_sys_state(self, v: Vehicle, msg: ExtendedSysState) -> None:
        v.landed_state = int(msg.landed_state)

    def _on_estimator(self, v: Vehicle, msg: EstimatorFlags) -> None:
        v.ekf_flags = int(msg.flags)

    def _on_sys_status(self, v: Vehicle, msg: SysStatus) -> None:
        v.sensors = (
            int(msg.onboard_control_sensors_present),
            int(msg.onboard_control_sensors_enabled),
            int(msg.onboard_control_sensors_health),
        )

    def _on_home(self, v: Vehicle, msg: HomePosition) -> None:
        v.home = (msg.latitude * 1e-7, msg.longitude * 1e-7, msg.altitude * 1e-3)

    def _on_adsb(self, v: Vehicle, msg: AdsbVehicle) -> None:
        if self.adsb is not None and v.role == "pursuer":
            self.adsb.handle(msg, self.clock.now())

    def _on_statustext(self, v: Vehicle, msg: StatusText) -> None:
        log.info("vehicle %d says: %s", v.sysid, msg.text)

    # ------------------------------------------------------------------ queries
    def missing(self, ids: Iterable[int] | None = None) -> list[int]:
        """Vehicles (by default every pursuer and every target tracked by its own
        telemetry) that have not bound yet; ADS-B targets never bind (see ``adsb``)."""
        wanted = list(ids) if ids is not None else self.pursuer_ids + self.target_ids
        return [s for s in wanted if s not in self.vehicles and s in self._roles]

    def tracked_ids(self) -> list[int]:
        """Every system id with a state to watch: bound vehicles and ADS-B targets."""
        return [*self.vehicles, *(self.adsb.target_ids if self.adsb is not None else ())]

    def pursuers(self) -> list[Vehicle]:
        return [self.vehicles[s] for s in self.pursuer_ids if s in self.vehicles]

    async def wait_change(self, timeout_s: float | None) -> None:
        """Return after the next heartbeat (or after ``timeout_s`` simulated seconds, and
        at least 50 ms of wall time on a scaled clock; None: no timeout)."""
        ev = self.changed
        try:
            async with self.clock.timeout(timeout_s, min_wall_s=0.05):
                await ev.wait()
        except TimeoutError:
            pass
