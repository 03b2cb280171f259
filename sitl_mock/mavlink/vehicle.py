"""One simulated MAVLink system: a PX4 / ArduPilot multicopter pursuer, or an evader.

A vehicle owns its protocol state (armed flag, flight mode, parameters, the last
attitude setpoint, stream rates) and answers the messages routed to it through a
dispatch table keyed by message type. It never touches the world: each world step the
runner asks a pursuer for its :class:`Demand` (what the autopilot's controller wants:
hold a point, follow an attitude setpoint, ...) and hands back a :class:`Snapshot` of
where the world put it. All times are simulated seconds.

A pursuer may start on the ground (``MockSitl(grounded=True)``): disarmed, on the floor.
It then takes what a ground station needs to fly it up: mode changes while landed,
arming (the mode is kept), MAV_CMD_NAV_TAKEOFF (PX4: AUTO.TAKEOFF to an AMSL altitude,
then AUTO.LOITER there; Copter: a GUIDED take-off to metres above home, then it holds in
GUIDED) and position setpoints (SET_POSITION_TARGET_LOCAL_NED / _GLOBAL_INT) in
OFFBOARD / GUIDED, flown by the hold position loop.
"""

from __future__ import annotations

import logging
import math
from collections import Counter
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Literal

from sitl_mock.mavlink.autopilots import AutopilotProfile, FlightMode, ModeKind
from sitl_mock.mavlink.dialect import Encoder, mavlink
from sitl_mock.mavlink.params import ParamStore
from sitl_mock.mavlink.telemetry import STREAMABLE, Snapshot, build_stream_message
from swarmcore.frames import geodetic_to_enu
from swarmcore.scenario import OriginConfig

__all__ = ["Demand", "EvaderVehicle", "PursuerVehicle", "Reply", "SimVehicle", "Stream"]

log = logging.getLogger(__name__)

Reply = Callable[[mavlink.MAVLink_message], None]
FORCE_MAGIC = 21196  # MAV_CMD_COMPONENT_ARM_DISARM param2: force, even in flight
MAX_STREAM_HZ = 100.0
# PX4 accepts OFFBOARD only while offboard setpoints are fresher than this.
OFFBOARD_STREAM_FRESH_S = 0.5
# Landed: on the floor (within this height) and (nearly) at rest, as a land detector says.
LANDED_HEIGHT_M = 0.5
LANDED_SPEED_M_S = 0.5
# PX4's AUTO.TAKEOFF is done (and switches to AUTO.LOITER) this close to its altitude.
TAKEOFF_DONE_M = 1.0
# A take-off must climb at least this much (a lower altitude is refused).
TAKEOFF_MIN_CLIMB_M = 1.0
# A position setpoint farther than this from the origin is refused as absurd.
POSITION_SETPOINT_MAX_M = 100_000.0
_POS_IGNORE = (
    mavlink.POSITION_TARGET_TYPEMASK_X_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_Y_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_Z_IGNORE
)
# SET_POSITION_TARGET_GLOBAL_INT frames: altitude AMSL, or above home.
_GLOBAL_AMSL_FRAMES = (mavlink.MAV_FRAME_GLOBAL, mavlink.MAV_FRAME_GLOBAL_INT)
_GLOBAL_RELATIVE_FRAMES = (
    mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT,
    mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
)

# Messages a GCS or MAVSDK sends routinely that need no answer: handled as no-ops.
_IGNORED = frozenset(
    {
        "HEARTBEAT",
        "REQUEST_DATA_STREAM",
        "SYSTEM_TIME",
        "COMMAND_ACK",
        "MANUAL_CONTROL",
        "RC_CHANNELS_OVERRIDE",
        "MISSION_ACK",
        "STATUSTEXT",
        "PARAM_VALUE",
        "GPS_RTCM_DATA",
    }
)


@dataclass
class Stream:
    """A periodic message: ``period_s`` None when off; ``next_due_s`` simulated."""

    msg_id: int
    default_period_s: float | None
    period_s: float | None
    next_due_s: float = 0.0
    sent: int = 0


@dataclass(frozen=True)
class Demand:
    """What a pursuer's autopilot commands for the next world step.

    ``off``: disarmed, no thrust. ``hold``: position loop to ``target_enu_m`` (at most
    ``speed_m_s`` when given: a take-off climbs at the autopilot's climb rate).
    ``level``: velocity loop to rest. ``attitude``: thrust direction from ``q_ned`` with
    load factor ``load_factor``. ``attitude_climb``: thrust direction from ``q_ned``,
    vertical thrust chosen to climb at ``climb_m_s`` (ArduPilot's default reading).
    """

    kind: Literal["off", "hold", "level", "attitude", "attitude_climb"]
    target_enu_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    q_ned: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)
    load_factor: float = 1.0
    climb_m_s: float = 0.0
    speed_m_s: float | None = None


@dataclass
class VehicleCounters:
    handled: int = 0
    ignored: int = 0
    unhandled: Counter[str] = field(default_factory=Counter)
    handler_errors: int = 0
    commands: int = 0
    commands_rejected: int = 0
    setpoints: int = 0
    setpoints_invalid: int = 0
    failsafes: int = 0
    fault_refusals: int = 0  # mode changes refused by the refuse-modes fault
    takeoffs: int = 0
    takeoffs_refused: int = 0
    position_setpoints: int = 0


class SimVehicle:
    """The protocol part every simulated system shares."""

    kind: Literal["pursuer", "evader"]

    def __init__(self, system_id: int, index: int, stream_rates_hz: Mapping[int, float]) -> None:
        self.system_id = system_id
        self.index = index  # position in the world's pursuer or evader tensors
        self.encoder = Encoder(system_id)
        self.outputs: list[Callable[[bytes], None]] = []
        self.counters = VehicleCounters()
        self.snapshot: Snapshot | None = None
        # What telemetry reports when it differs from the truth (a GPS glitch fault).
        self.reported: Snapshot | None = None
        self.streams: dict[int, Stream] = {}
        for msg_id, hz in stream_rates_hz.items():
            period = 1.0 / hz if hz > 0 else None
            self.streams[msg_id] = Stream(msg_id, period, period)
        self._warned: set[str] = set()
        self._dispatch: dict[str, Callable[[mavlink.MAVLink_message, Reply, float], None]] = {}

    # ------------------------------------------------------------ outgoing
    def emit(self, msg: mavlink.MAVLink_message) -> None:
        """Pack once, send on every link of this vehicle."""
        buf = self.encoder.pack(msg)
        for out in self.outputs:
            out(buf)

    def heartbeat(self) -> mavlink.MAVLink_message:
        raise NotImplementedError

    def stream_message(self, msg_id: int, t_s: float) -> mavlink.MAVLink_message | None:
        if msg_id == mavlink.MAVLINK_MSG_ID_HEARTBEAT:
            return self.heartbeat()
        snap = self.reported or self.snapshot
        if snap is None:
            return None
        return build_stream_message(msg_id, snap, t_s)

    # ------------------------------------------------------------ incoming
    def handle(self, msg: mavlink.MAVLink_message, reply: Reply, now_s: float) -> None:
        """Dispatch one message addressed to this system; a failing handler is counted
        and logged, never raised into the link."""
        name = msg.get_type()
        handler = self._dispatch.get(name)
        if handler is None:
            if name in _IGNORED:
                self.counters.ignored += 1
            else:
                self.counters.unhandled[name] += 1
                if name not in self._warned:
                    self._warned.add(name)
                    log.info("system %d ignores %s (not emulated)", self.system_id, name)
            return
        try:
            handler(msg, reply, now_s)
            self.counters.handled += 1
        except Exception:
            self.counters.handler_errors += 1
            log.exception("system %d: handler for %s failed", self.system_id, name)


class EvaderVehicle(SimVehicle):
    """An intruder: it flies the world's evasion strategy and only publishes telemetry.

    Its heartbeat says MAV_AUTOPILOT_INVALID (a tracked target, not an autopilot), so a
    client looking for "the first autopilot" never picks an evader.
    """

    kind = "evader"

    def handle(self, msg: mavlink.MAVLink_message, reply: Reply, now_s: float) -> None:
        # A target takes no commands: everything sent to it is ignored, by design.
        self.counters.ignored += 1

    def heartbeat(self) -> mavlink.MAVLink_message:
        return mavlink.MAVLink_heartbeat_message(
            mavlink.MAV_TYPE_QUADROTOR,
            mavlink.MAV_AUTOPILOT_INVALID,
            0,
            0,
            mavlink.MAV_STATE_ACTIVE,
            3,
        )


class PursuerVehicle(SimVehicle):
    """A multicopter autopilot as PX4 (or ArduPilot Copter) presents itself over MAVLink."""

    kind = "pursuer"

    def __init__(
        self,
        system_id: int,
        index: int,
        profile: AutopilotProfile,
        hover_thrust: float,
        stream_rates_hz: Mapping[int, float],
        floor_m: float,
        *,
        ceiling_m: float = math.inf,
        origin: OriginConfig | None = None,
    ) -> None:
        super().__init__(system_id, index, stream_rates_hz)
        self.profile = profile
        self.params = ParamStore(
            profile.params(system_id, hover_thrust), bytewise_ints=profile.bytewise_int_params
        )
        self.armed = True  # pursuers start in flight, and a flying vehicle is armed
        self.landed = False
        self.mode: FlightMode = profile.mode_named(profile.initial_mode)
        self.mode_entered_s = 0.0
        self.target_enu_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
        self._floor_m = floor_m
        self._ceiling_m = ceiling_m
        # Geodetic origin of the shared local frame (home of every vehicle); needed for
        # global position setpoints and PX4's AMSL take-off altitude.
        self._origin = origin
        self.takeoff_alt_m: float | None = None  # a take-off in progress (or just done)
        self.takeoff_t_s: float | None = None
        self.position_sp_enu_m: tuple[float, float, float] | None = None
        self.position_sp_t_s: float | None = None
        self.setpoint_q_ned: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)
        self.setpoint_thrust = 0.0
        self.setpoint_t_s: float | None = None
        self.refuse_modes = False  # the fault: every mode change answered with a refusal
        self._loss_reported = False
        self._commands: dict[
            int, Callable[[list[float], float], tuple[int, list[mavlink.MAVLink_message]]]
        ] = {
            mavlink.MAV_CMD_COMPONENT_ARM_DISARM: self._cmd_arm_disarm,
            mavlink.MAV_CMD_DO_SET_MODE: self._cmd_set_mode,
            mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH: self._cmd_rtl,
            mavlink.MAV_CMD_NAV_LAND: self._cmd_land,
            mavlink.MAV_CMD_NAV_TAKEOFF: self._cmd_takeoff,
            mavlink.MAV_CMD_REQUEST_MESSAGE: self._cmd_request_message,
            mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: self._cmd_capabilities,
            mavlink.MAV_CMD_SET_MESSAGE_INTERVAL: self._cmd_set_interval,
            mavlink.MAV_CMD_GET_MESSAGE_INTERVAL: self._cmd_get_interval,
        }
        self._dispatch = {
            "COMMAND_LONG": self._on_command_long,
            "COMMAND_INT": self._on_command_int,
            "SET_ATTITUDE_TARGET": self._on_set_attitude_target,
            "SET_POSITION_TARGET_LOCAL_NED": self._on_set_position_target_local_ned,
            "SET_POSITION_TARGET_GLOBAL_INT": self._on_set_position_target_global_int,
            "PARAM_REQUEST_LIST": self._on_param_request_list,
            "PARAM_REQUEST_READ": self._on_param_request_read,
            "PARAM_SET": self._on_param_set,
            "PING": self._on_ping,
            "TIMESYNC": self._on_timesync,
            "MISSION_REQUEST_LIST": self._on_mission_request_list,
            "FILE_TRANSFER_PROTOCOL": self._on_ftp,
        }

    # ------------------------------------------------------------ state
    @property
    def hover_thrust(self) -> float:
        return self.params.get(self.profile.hover_param)

    @property
    def setpoint_timeout_s(self) -> float:
        return self.params.get(self.profile.setpoint_timeout_param)

    def _pos(self) -> tuple[float, float, float]:
        return self.snapshot.pos_enu_m if self.snapshot is not None else self.target_enu_m

    def on_ground(self) -> bool:
        """Landed (what EXTENDED_SYS_STATE reports ON_GROUND): see :meth:`update_landed`."""
        return self.landed

    def update_landed(self, up_m: float, speed_m_s: float) -> bool:
        """The land detector, after each world step: a vehicle lands when it comes to
        rest on the floor disarmed or landing (LAND), and is airborne once above it. A
        fleet deployed in flight starts airborne, even one deployed at the floor."""
        low = up_m <= self._floor_m + LANDED_HEIGHT_M
        if not low:
            self.landed = False
        elif speed_m_s < LANDED_SPEED_M_S and (not self.armed or self.mode.kind is ModeKind.LAND):
            self.landed = True
        return self.landed

    def ground(self, pos_enu_m: tuple[float, float, float], now_s: float) -> None:
        """Start landed at ``pos_enu_m`` (on the floor): disarmed, in the initial mode."""
        self.armed = False
        self.landed = True
        self.mode = self.profile.mode_named(self.profile.initial_mode)
        self.mode_entered_s = now_s
        self.target_enu_m = pos_enu_m
        self.takeoff_alt_m = self.takeoff_t_s = None
        self.position_sp_enu_m = self.position_sp_t_s = None
        self.setpoint_t_s = None

    def _last_setpoint_s(self) -> float | None:
        """When the last offboard setpoint of any kind (attitude or position) arrived."""
        times = [t for t in (self.setpoint_t_s, self.position_sp_t_s) if t is not None]
        return max(times) if times else None

    def _climb_speed_m_s(self) -> float:
        p = self.profile
        return self.params.get(p.climb_speed_param) * p.climb_speed_scale

    def set_mode(self, mode: FlightMode, now_s: float) -> None:
        """Enter ``mode`` and fix the point it holds (where the vehicle is now)."""
        e, n, u = self._pos()
        if mode != self.mode and mode.kind is not ModeKind.TAKEOFF:
            self.takeoff_alt_m = self.takeoff_t_s = None  # a new mode ends a take-off
        if mode.kind is ModeKind.RTL:
            self.target_enu_m = (0.0, 0.0, u)
        elif mode.kind is ModeKind.LAND:
            self.target_enu_m = (e, n, self._floor_m)
        elif mode.kind is ModeKind.TAKEOFF:
            alt = self.takeoff_alt_m
            if alt is None:  # AUTO.TAKEOFF by mode change: PX4's MIS_TAKEOFF_ALT above it
                alt = self.takeoff_alt_m = min(
                    u + max(self.params.get("MIS_TAKEOFF_ALT"), TAKEOFF_MIN_CLIMB_M),
                    self._ceiling_m - TAKEOFF_DONE_M,
                )
                self.takeoff_t_s = now_s
            self.target_enu_m = (e, n, alt)
        elif mode != self.mode or mode.kind is not ModeKind.HOLD:
            self.target_enu_m = (e, n, u)
        self.mode = mode
        self.mode_entered_s = now_s
        self.emit(self.heartbeat())  # let clients see the change at once (MAVSDK waits for it)

    def demand(self, now_s: float) -> Demand:
        """The controller's demand for the next step; runs the setpoint-loss failsafe."""
        if not self.armed:
            return Demand("off")
        kind = self.mode.kind
        if kind is ModeKind.TAKEOFF:
            # PX4 AUTO.TAKEOFF: straight up at the take-off climb rate, then AUTO.LOITER.
            if abs(self._pos()[2] - self.target_enu_m[2]) <= TAKEOFF_DONE_M:
                self.takeoff_alt_m = None
                self.set_mode(self.profile.mode_named(self.profile.hold_mode), now_s)
                return Demand("hold", target_enu_m=self.target_enu_m)
            return Demand("hold", target_enu_m=self.target_enu_m, speed_m_s=self._climb_speed_m_s())
        if kind is ModeKind.EXTERNAL:
            if self.takeoff_alt_m is not None and self.takeoff_t_s is not None:
                # Copter's GUIDED take-off: climb, then hold there until a newer setpoint.
                last = self._last_setpoint_s()
                if last is None or last <= self.takeoff_t_s:
                    return Demand(
                        "hold", target_enu_m=self.target_enu_m, speed_m_s=self._climb_speed_m_s()
                    )
                self.takeoff_alt_m = self.takeoff_t_s = None
            pos_t, att_t = self.position_sp_t_s, self.setpoint_t_s
            use_pos = pos_t is not None and (att_t is None or pos_t > att_t)
            last_t = pos_t if use_pos else att_t
            fresh_since = (
                last_t is not None and last_t >= self.mode_entered_s - OFFBOARD_STREAM_FRESH_S
            )
            stale = last_t is None or now_s - last_t > self.setpoint_timeout_s
            if use_pos and not self.profile.loss_switches_to_hold:
                stale = False  # Copter keeps flying to a position target: no GUID_TIMEOUT
            if stale and self.profile.loss_switches_to_hold:
                # PX4 COM_OF_LOSS_T: offboard lost -> failsafe into hold at the current position.
                self.counters.failsafes += 1
                log.info("system %d: offboard setpoints lost, holding", self.system_id)
                self.set_mode(self.profile.mode_named(self.profile.hold_mode), now_s)
                return Demand("hold", target_enu_m=self.target_enu_m)
            if not fresh_since:
                # ArduPilot in GUIDED before its first setpoint: position hold.
                return Demand("hold", target_enu_m=self.target_enu_m)
            if use_pos:
                assert self.position_sp_enu_m is not None  # set with position_sp_t_s
                self._loss_reported = False
                return Demand("hold", target_enu_m=self.position_sp_enu_m)
            if stale:
                # ArduPilot GUID_TIMEOUT: stay in GUIDED, level off, stop climbing.
                if not self._loss_reported:
                    self._loss_reported = True
                    self.counters.failsafes += 1
                return Demand("level")
            self._loss_reported = False
            return self._attitude_demand()
        return Demand("hold", target_enu_m=self.target_enu_m)

    def _attitude_demand(self) -> Demand:
        q, thrust = self.setpoint_q_ned, self.setpoint_thrust
        if self.profile.name == "ardupilot" and not int(self.params.get("GUID_OPTIONS")) & 8:
            # ArduPilot reads thrust as a climb rate: 0.5 holds altitude, 1 / 0 full up / down.
            up = (thrust - 0.5) * 2.0
            speed = self.params.get("WPNAV_SPEED_UP" if up > 0 else "WPNAV_SPEED_DN") / 100.0
            return Demand("attitude_climb", q_ned=q, climb_m_s=up * speed)
        return Demand("attitude", q_ned=q, load_factor=thrust / self.hover_thrust)

    # ------------------------------------------------------------ messages out
    def heartbeat(self) -> mavlink.MAVLink_message:
        base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED
        if self.mode.kind in (
            ModeKind.EXTERNAL,
            ModeKind.HOLD,
            ModeKind.RTL,
            ModeKind.LAND,
            ModeKind.TAKEOFF,
        ):
            base |= mavlink.MAV_MODE_FLAG_GUIDED_ENABLED | mavlink.MAV_MODE_FLAG_AUTO_ENABLED
        if self.armed:
            base |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        state = mavlink.MAV_STATE_ACTIVE if self.armed else mavlink.MAV_STATE_STANDBY
        return mavlink.MAVLink_heartbeat_message(
            mavlink.MAV_TYPE_QUADROTOR,
            self.profile.autopilot_id,
            base,
            self.mode.custom_mode,
            state,
            3,
        )

    def autopilot_version(self) -> mavlink.MAVLink_message:
        caps = (
            mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2
            | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
            | mavlink.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
            | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_INT
        )
        caps |= (
            mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
            if self.params.bytewise_ints
            else mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST
        )
        return mavlink.MAVLink_autopilot_version_message(
            caps,
            self.profile.flight_sw_version,
            0,
            0,
            0,
            [0] * 8,
            [0] * 8,
            [0] * 8,
            0,
            0,
            0x5157_0000_0000 + self.system_id,
            [0] * 18,
        )

    # ------------------------------------------------------------ commands
    def _on_command_long(self, msg: mavlink.MAVLink_message, reply: Reply, now_s: float) -> None:
        if msg.target_component not in (0, mavlink.MAV_COMP_ID_AUTOPILOT1):
            self.counters.ignored += 1
            return
        params = [
            msg.param1,
            msg.param2,
            msg.param3,
            msg.param4,
            msg.param5,
            msg.param6,
            msg.param7,
        ]
        self._command(msg, msg.command, params, reply, now_s)

    def _on_command_int(self, msg: mavlink.MAVLink_message, reply: Reply, now_s: float) -> None:
        if msg.target_component not in (0, mavlink.MAV_COMP_ID_AUTOPILOT1):
            self.counters.ignored += 1
            return
        params = [msg.param1, msg.param2, msg.param3, msg.param4, float(msg.x), float(msg.y), msg.z]
        self._command(msg, msg.command, params, reply, now_s)

    def _command(
        self,
        msg: mavlink.MAVLink_message,
        command: int,
        params: list[float],
        reply: Reply,
        now_s: float,
    ) -> None:
        self.counters.commands += 1
        handler = self._commands.get(command)
        followups: list[mavlink.MAVLink_message] = []
        if handler is None:
            result = mavlink.MAV_RESULT_UNSUPPORTED
        else:
            result, followups = handler(params, now_s)
        if result != mavlink.MAV_RESULT_ACCEPTED:
            self.counters.commands_rejected += 1
        reply(
            mavlink.MAVLink_command_ack_message(
                command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent()
            )
        )
        for extra in followups:
            reply(extra)

    def _cmd_arm_disarm(
        self, p: list[float], now_s: float
    ) -> tuple[int, list[mavlink.MAVLink_message]]:
        # Unused parameters may be NaN (MAVSDK sends NaN for "reserved"); only param1
        # must be a valid arm (1) or disarm (0).
        if not math.isfinite(p[0]) or p[0] not in (0.0, 1.0):
            return mavlink.MAV_RESULT_DENIED, []
        arm = p[0] == 1.0
        if arm == self.armed:
            return mavlink.MAV_RESULT_ACCEPTED, []
        if arm:
            landed = self.on_ground()
            self.armed = True
            if landed:
                # On the ground an autopilot arms in the mode it is in (GUIDED, LOITER).
                self.target_enu_m = self._pos()
                self.emit(self.heartbeat())
            else:
                self.set_mode(self.profile.mode_named(self.profile.hold_mode), now_s)
            return mavlink.MAV_RESULT_ACCEPTED, []
        in_air = self.snapshot is None or self.snapshot.pos_enu_m[2] > self._floor_m + 0.5
        forced = math.isfinite(p[1]) and round(p[1]) == FORCE_MAGIC
        if in_air and not forced:
            return self.profile.disarm_in_air_result, []
        self.armed = False
        self.emit(self.heartbeat())
        return mavlink.MAV_RESULT_ACCEPTED, []

    def _cmd_set_mode(
        self, p: list[float], now_s: float
    ) -> tuple[int, list[mavlink.MAVLink_message]]:
        if not (math.isfinite(p[0]) and math.isfinite(p[1])):
            return mavlink.MAV_RESULT_DENIED, []  # not a value at all
        sub = p[2] if math.isfinite(p[2]) else 0.0  # a NaN sub mode means none
        mode = self.profile.mode_from_command(p[0], p[1], sub)
        if mode is None:
            return self.profile.unknown_mode_result, []
        # Disarmed, a vehicle changes modes only on the ground (not falling out of the sky).
        if mode.kind is ModeKind.REFUSED or not (self.armed or self.on_ground()):
            return self.profile.mode_refused_result, []
        if mode.kind is ModeKind.TAKEOFF and not (self.armed and self.on_ground()):
            return self.profile.mode_refused_result, []
        if self.refuse_modes and mode != self.mode:
            self.counters.fault_refusals += 1
            return self.profile.mode_refused_result, []
        if (
            mode.kind is ModeKind.EXTERNAL
            and self.profile.external_needs_stream
            and mode != self.mode
        ):
            last = self._last_setpoint_s()
            fresh = last is not None and now_s - last <= OFFBOARD_STREAM_FRESH_S
            if not fresh:
                return self.profile.mode_refused_result, []
        if mode != self.mode:
            if mode.kind is ModeKind.TAKEOFF:
                self.takeoff_alt_m = None  # AUTO.TAKEOFF picks MIS_TAKEOFF_ALT
            self.set_mode(mode, now_s)
        return mavlink.MAV_RESULT_ACCEPTED, []

    def _cmd_takeoff(
        self, p: list[float], now_s: float
    ) -> tuple[int, list[mavlink.MAVLink_message]]:
        """MAV_CMD_NAV_TAKEOFF: param7 the altitude (PX4 AMSL, NaN: MIS_TAKEOFF_ALT above
        the vehicle; Copter metres above home). Refused unless armed and landed (and, for
        Copter, in GUIDED), as the autopilots refuse it."""
        prof = self.profile
        e, n, u = self._pos()
        refused = prof.takeoff_refused_result
        why = ""
        if not self.armed:
            why = "disarmed"
        elif not self.on_ground():
            why = "not landed"
        elif prof.takeoff_in_external and self.mode.kind is not ModeKind.EXTERNAL:
            why = f"in {self.mode.name}, not GUIDED"
        elif self.refuse_modes:
            self.counters.fault_refusals += 1
            why, refused = "the refuse-modes fault", prof.mode_refused_result
        alt = p[6]
        if not why:
            if not math.isfinite(alt):
                if prof.takeoff_alt_amsl:
                    alt = u + max(self.params.get("MIS_TAKEOFF_ALT"), TAKEOFF_MIN_CLIMB_M)
                else:
                    why = "no take-off altitude (param7 NaN)"
            elif prof.takeoff_alt_amsl:
                if self._origin is None:
                    why = "no geodetic origin to read an AMSL altitude"
                else:
                    at = self.snapshot or self._origin
                    lat, lon = (at.lat_deg, at.lon_deg)
                    alt = geodetic_to_enu(lat, lon, alt, self._origin)[2]
        if not why and not alt >= u + TAKEOFF_MIN_CLIMB_M:
            why = f"take-off altitude {alt:.1f} m is not above the vehicle ({u:.1f} m)"
        if why:
            self.counters.takeoffs_refused += 1
            log.info("system %d refuses take-off: %s", self.system_id, why)
            return refused, []
        self.counters.takeoffs += 1
        self.takeoff_alt_m = min(alt, self._ceiling_m - TAKEOFF_DONE_M)
        self.takeoff_t_s = now_s
        if prof.takeoff_in_external:
            self.target_enu_m = (e, n, self.takeoff_alt_m)
            self.emit(self.heartbeat())
        else:
            self.set_mode(next(m for m in prof.modes if m.kind is ModeKind.TAKEOFF), now_s)
        return mavlink.MAV_RESULT_ACCEPTED, []

    def _cmd_rtl(self, p: list[float], now_s: float) -> tuple[int, list[mavlink.MAVLink_message]]:
        return self._enter_kind(ModeKind.RTL, now_s)

    def _cmd_land(self, p: list[float], now_s: float) -> tuple[int, list[mavlink.MAVLink_message]]:
        return self._enter_kind(ModeKind.LAND, now_s)

    def _enter_kind(
        self, kind: ModeKind, now_s: float
    ) -> tuple[int, list[mavlink.MAVLink_message]]:
        if not self.armed:
            return self.profile.mode_refused_result, []
        mode = next(m for m in self.profile.modes if m.kind is kind)
        if self.refuse_modes and mode != self.mode:
            self.counters.fault_refusals += 1
            return self.profile.mode_refused_result, []
        if mode != self.mode:
            self.set_mode(mode, now_s)
        return mavlink.MAV_RESULT_ACCEPTED, []

    def _one_shot(self, msg_id: int, now_s: float) -> mavlink.MAVLink_message | None:
        if msg_id == mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            return self.autopilot_version()
        if msg_id == mavlink.MAVLINK_MSG_ID_HEARTBEAT or msg_id in STREAMABLE:
            return self.stream_message(msg_id, now_s)
        return None

    def _cmd_request_message(
        self, p: list[float], now_s: float
    ) -> tuple[int, list[mavlink.MAVLink_message]]:
        if not math.isfinite(p[0]) or p[0] < 0 or p[0] != int(p[0]):
            return mavlink.MAV_RESULT_DENIED, []
        msg = self._one_shot(int(p[0]), now_s)
        if msg is None:
            return mavlink.MAV_RESULT_DENIED, []
        return mavlink.MAV_RESULT_ACCEPTED, [msg]

    def _cmd_capabilities(
        self, p: list[float], now_s: float
    ) -> tuple[int, list[mavlink.MAVLink_message]]:
        return mavlink.MAV_RESULT_ACCEPTED, [self.autopilot_version()]

    def _cmd_set_interval(
        self, p: list[float], now_s: float
    ) -> tuple[int, list[mavlink.MAVLink_message]]:
        msg_id, interval_us = p[0], p[1]
        if not (math.isfinite(msg_id) and math.isfinite(interval_us)) or interval_us < -1:
            return mavlink.MAV_RESULT_DENIED, []
        stream = self.streams.get(int(msg_id))
        if stream is None:
            if int(msg_id) not in STREAMABLE:
                return mavlink.MAV_RESULT_DENIED, []
            stream = self.streams[int(msg_id)] = Stream(int(msg_id), None, None)
        if interval_us == -1:
            stream.period_s = None
        elif interval_us == 0:
            stream.period_s = stream.default_period_s
        else:
            stream.period_s = max(interval_us * 1e-6, 1.0 / MAX_STREAM_HZ)
        stream.next_due_s = now_s
        return mavlink.MAV_RESULT_ACCEPTED, []

    def _cmd_get_interval(
        self, p: list[float], now_s: float
    ) -> tuple[int, list[mavlink.MAVLink_message]]:
        if not (math.isfinite(p[0]) and 0 <= p[0] <= 0xFFFF):
            return mavlink.MAV_RESULT_DENIED, []  # MESSAGE_INTERVAL carries a uint16 id
        stream = self.streams.get(int(p[0]))
        interval = -1 if stream is None or stream.period_s is None else round(stream.period_s * 1e6)
        return mavlink.MAV_RESULT_ACCEPTED, [
            mavlink.MAVLink_message_interval_message(int(p[0]), interval)
        ]

    # ------------------------------------------------------------ setpoints
    def _on_set_attitude_target(
        self, msg: mavlink.MAVLink_message, reply: Reply, now_s: float
    ) -> None:
        q = tuple(float(v) for v in msg.q)
        thrust = float(msg.thrust)
        mask = int(msg.type_mask)
        use_q = not mask & mavlink.ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE
        use_thrust = not mask & mavlink.ATTITUDE_TARGET_TYPEMASK_THROTTLE_IGNORE
        norm = math.sqrt(sum(v * v for v in q))
        if (use_q and (not all(math.isfinite(v) for v in q) or not 0.5 < norm < 1.5)) or (
            use_thrust and not math.isfinite(thrust)
        ):
            self.counters.setpoints_invalid += 1
            return
        if use_q:
            self.setpoint_q_ned = (q[0] / norm, q[1] / norm, q[2] / norm, q[3] / norm)
        if use_thrust:
            self.setpoint_thrust = min(1.0, max(0.0, thrust))
        self.setpoint_t_s = now_s
        self.counters.setpoints += 1

    def _on_set_position_target_local_ned(
        self, msg: mavlink.MAVLink_message, reply: Reply, now_s: float
    ) -> None:
        frame = int(msg.coordinate_frame)
        if frame != mavlink.MAV_FRAME_LOCAL_NED:
            self.counters.unhandled[f"SET_POSITION_TARGET_LOCAL_NED(frame {frame})"] += 1
            return
        self._position_setpoint(
            int(msg.type_mask), (float(msg.y), float(msg.x), -float(msg.z)), now_s
        )

    def _on_set_position_target_global_int(
        self, msg: mavlink.MAVLink_message, reply: Reply, now_s: float
    ) -> None:
        frame = int(msg.coordinate_frame)
        origin = self._origin
        if origin is None or frame not in (*_GLOBAL_AMSL_FRAMES, *_GLOBAL_RELATIVE_FRAMES):
            self.counters.unhandled[f"SET_POSITION_TARGET_GLOBAL_INT(frame {frame})"] += 1
            return
        lat, lon, alt = msg.lat_int * 1e-7, msg.lon_int * 1e-7, float(msg.alt)
        if not (-90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0 and math.isfinite(alt)):
            self.counters.setpoints_invalid += 1
            return
        if frame in _GLOBAL_RELATIVE_FRAMES:
            alt += origin.alt_m  # home is the origin
        self._position_setpoint(int(msg.type_mask), geodetic_to_enu(lat, lon, alt, origin), now_s)

    def _position_setpoint(self, mask: int, enu: tuple[float, float, float], now_s: float) -> None:
        """A position target (velocity, acceleration and yaw fields are not emulated)."""
        if mask & _POS_IGNORE:
            self.counters.unhandled["SET_POSITION_TARGET(no position)"] += 1
            return
        if not all(math.isfinite(v) for v in enu) or math.hypot(enu[0], enu[1]) > (
            POSITION_SETPOINT_MAX_M
        ):
            self.counters.setpoints_invalid += 1
            return
        e, n, u = enu
        self.position_sp_enu_m = (e, n, min(max(u, self._floor_m), self._ceiling_m))
        self.position_sp_t_s = now_s
        self.counters.position_setpoints += 1

    # ------------------------------------------------------------ parameters
    def _param_value(self, name: str) -> mavlink.MAVLink_message:
        value, ptype = self.params.encode_wire(name)
        return mavlink.MAVLink_param_value_message(
            name.encode(), value, ptype, len(self.params), self.params.index_of(name)
        )

    def _on_param_request_list(
        self, msg: mavlink.MAVLink_message, reply: Reply, now_s: float
    ) -> None:
        for name in self.params.names():
            reply(self._param_value(name))

    def _on_param_request_read(
        self, msg: mavlink.MAVLink_message, reply: Reply, now_s: float
    ) -> None:
        name = (
            _param_name(msg.param_id)
            if msg.param_index < 0
            else self.params.name_at(msg.param_index)
        )
        if name is not None and name in self.params:
            reply(self._param_value(name))
        else:
            self.counters.unhandled["PARAM_REQUEST_READ(unknown)"] += 1

    def _on_param_set(self, msg: mavlink.MAVLink_message, reply: Reply, now_s: float) -> None:
        name = _param_name(msg.param_id)
        if name not in self.params:
            self.counters.unhandled["PARAM_SET(unknown)"] += 1
            return
        value = self.params.decode_wire(name, float(msg.param_value), int(msg.param_type))
        if value is not None:
            self.params.set(name, value)
        reply(self._param_value(name))  # the value now held: unchanged when refused

    # ------------------------------------------------------------ misc protocol
    def _on_ping(self, msg: mavlink.MAVLink_message, reply: Reply, now_s: float) -> None:
        if msg.target_system != 0:
            return  # a response to someone's ping, not a request
        reply(
            mavlink.MAVLink_ping_message(
                msg.time_usec, msg.seq, msg.get_srcSystem(), msg.get_srcComponent()
            )
        )

    def _on_timesync(self, msg: mavlink.MAVLink_message, reply: Reply, now_s: float) -> None:
        if msg.tc1 == 0:
            reply(mavlink.MAVLink_timesync_message(int(now_s * 1e9), msg.ts1))

    def _on_mission_request_list(
        self, msg: mavlink.MAVLink_message, reply: Reply, now_s: float
    ) -> None:
        mission_type = getattr(msg, "mission_type", 0)
        reply(
            mavlink.MAVLink_mission_count_message(
                msg.get_srcSystem(), msg.get_srcComponent(), 0, mission_type
            )
        )

    def _on_ftp(self, msg: mavlink.MAVLink_message, reply: Reply, now_s: float) -> None:
        payload = bytes(msg.payload)
        if len(payload) < 12:
            self.counters.unhandled["FILE_TRANSFER_PROTOCOL(short)"] += 1
            return
        seq = payload[0] | payload[1] << 8
        opcode = payload[3]
        # No file system: NAK everything. Opens and listings get FileNotFound (10), so
        # MAVProxy falls back to the ordinary parameter protocol; the rest Fail (1).
        err = 10 if opcode in (3, 4, 6, 11) else 1
        out = bytearray(251)
        out[0], out[1] = (seq + 1) & 0xFF, ((seq + 1) >> 8) & 0xFF
        out[2] = payload[2]
        out[3] = 129  # NAK
        out[4] = 1
        out[5] = opcode
        out[12] = err
        reply(
            mavlink.MAVLink_file_transfer_protocol_message(
                0, msg.get_srcSystem(), msg.get_srcComponent(), list(out)
            )
        )


def _param_name(raw: bytes | str) -> str:
    if isinstance(raw, bytes):
        raw = raw.decode("ascii", errors="replace")
    return raw.split("\x00", 1)[0]
