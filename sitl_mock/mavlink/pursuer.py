"""The autopilot's state machine: a PX4 / ArduPilot multicopter pursuer over MAVLink.

A pursuer owns its autopilot state (armed flag, flight mode, parameters, the last
attitude or position setpoint, a take-off in progress) and turns it into a
:class:`~sitl_mock.mavlink.physics.Demand` each world step (what the autopilot's
controller wants: hold a point, follow an attitude setpoint, ...); it never touches the
world, which hands back a :class:`~sitl_mock.mavlink.telemetry.Snapshot` of where it put
the vehicle. The protocol it shares with every simulated system (command plumbing,
parameters, streams) is :class:`~sitl_mock.mavlink.vehicle.SimVehicle`. All times are
simulated seconds.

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
from collections.abc import Mapping

from sitl_mock.mavlink.autopilots import AutopilotProfile, FlightMode, ModeKind
from sitl_mock.mavlink.dialect import mavlink
from sitl_mock.mavlink.errors import SitlConfigError
from sitl_mock.mavlink.params import ParamStore
from sitl_mock.mavlink.physics import Demand
from sitl_mock.mavlink.streams import StreamPolicy, request_data_stream
from sitl_mock.mavlink.telemetry import ESTIMATOR_REPORTS, POSITION_MESSAGES, estimator_report
from sitl_mock.mavlink.vehicle import CommandResult, Reply, SimVehicle
from swarmcore.frames import geodetic_to_enu
from swarmcore.scenario import OriginConfig

__all__ = ["PursuerVehicle", "angle_boost", "boot_options"]

log = logging.getLogger(__name__)

FORCE_MAGIC = 21196  # MAV_CMD_COMPONENT_ARM_DISARM param2: force, even in flight
# PX4 accepts OFFBOARD only while offboard setpoints are fresher than this.
OFFBOARD_STREAM_FRESH_S = 0.5
# Landed: on the floor (within this height) and (nearly) at rest, as a land detector says.
LANDED_HEIGHT_M = 0.5
LANDED_SPEED_M_S = 0.5
# PX4's AUTO.TAKEOFF is done (and switches to AUTO.LOITER) this close to its altitude.
TAKEOFF_DONE_M = 1.0
# A take-off must climb at least this much (a lower altitude is refused).
TAKEOFF_MIN_CLIMB_M = 1.0
# A cold-booting EKF reports itself uninitialised for this long (IMU alignment).
EKF_ALIGN_S = 5.0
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


def boot_options(
    profile: AutopilotProfile, streams: str | None, ekf_boot_s: float | None
) -> tuple[StreamPolicy, float]:
    """``MockSitl``'s ``streams`` and ``ekf_boot_s``, checked, with their defaults.

    ``streams`` None: as the stock autopilot, ``"on-request"`` for ArduPilot (HEARTBEAT
    only until a ground station asks), ``"always"`` for PX4. ``ekf_boot_s`` None: the
    profile's cold boot when ``streams="on-request"`` is asked for (a stock vehicle just
    powered up), else 0 (a vehicle already booted, as the tests and demos fly it).
    """
    stock: StreamPolicy = "on-request" if profile.name == "ardupilot" else "always"
    policy = stock if streams is None else streams
    if policy not in ("always", "on-request"):
        raise SitlConfigError("streams", streams, "must be 'on-request' or 'always'")
    if ekf_boot_s is None:
        ekf_boot_s = profile.cold_boot_ekf_s if streams == "on-request" else 0.0
    if not (isinstance(ekf_boot_s, int | float) and 0.0 <= ekf_boot_s < 3600.0):
        raise SitlConfigError("ekf_boot_s", ekf_boot_s, "must be seconds in [0, 3600)")
    return policy, float(ekf_boot_s)  # type: ignore[return-value]


def angle_boost(q_body_ned: tuple[float, float, float, float]) -> float:
    """ArduPilot's angle boost factor for a vehicle whose attitude is now ``q_body_ned``
    (AC_AttitudeControl_Multi::get_throttle_boosted): ``1 / cos(lean)``, the cosine at
    least 0.1, times an inverted factor ``clamp(10 cos(lean), 0, 1)``. The lean is the
    vehicle's current one (``_thrust_angle_rad``, set by thrust_vector_rotation_angles
    from the body attitude), not the setpoint's: a tilt step is boosted as it is flown."""
    _, x, y, _ = q_body_ned
    cos_lean = 1.0 - 2.0 * (x * x + y * y)  # body z . world down
    return min(1.0, max(0.0, 10.0 * cos_lean)) / min(1.0, max(0.1, cos_lean))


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
        streams: StreamPolicy = "always",
        ekf_boot_s: float = 0.0,
        tilt_max_deg: float = 45.0,
    ) -> None:
        super().__init__(system_id, index, stream_rates_hz, streams)
        self.profile = profile
        self.unstreamable = profile.unstreamable
        self.unknown_stream_result = profile.unknown_stream_result
        self.params = ParamStore(
            profile.params(system_id, hover_thrust, tilt_max_deg),
            bytewise_ints=profile.bytewise_int_params,
        )
        # Seconds after boot until the EKF has a position: no position, home, arming or
        # position-hold modes before (a cold start; 0: booted).
        self.ekf_boot_s = ekf_boot_s
        # Seconds after boot until the pre-flight checks pass (0: with the EKF): arming is
        # refused before, with the profile's refusal (PX4: TEMPORARILY_REJECTED), as a
        # stock PX4 refused 1-2 s after its estimator reported a position.
        self.prearm_s = 0.0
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
        self._commands.update(
            {
                mavlink.MAV_CMD_COMPONENT_ARM_DISARM: self._cmd_arm_disarm,
                mavlink.MAV_CMD_DO_SET_MODE: self._cmd_set_mode,
                mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH: self._cmd_rtl,
                mavlink.MAV_CMD_NAV_LAND: self._cmd_land,
                mavlink.MAV_CMD_NAV_TAKEOFF: self._cmd_takeoff,
                mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: self._cmd_capabilities,
            }
        )
        self._dispatch.update(
            {
                "SET_ATTITUDE_TARGET": self._on_set_attitude_target,
                "SET_POSITION_TARGET_LOCAL_NED": self._on_set_position_target_local_ned,
                "SET_POSITION_TARGET_GLOBAL_INT": self._on_set_position_target_global_int,
            }
        )
        if profile.name == "ardupilot":  # PX4 ignores the legacy stream request
            self._dispatch["REQUEST_DATA_STREAM"] = self._on_request_data_stream

    # ------------------------------------------------------------ state
    def ekf_ready(self, boot_s: float) -> bool:
        """Whether the EKF has a position ``boot_s`` simulated seconds after boot."""
        return boot_s >= self.ekf_boot_s

    def _needs_position(self, mode: FlightMode, now_s: float) -> bool:
        """A mode that needs a position (all but LAND), asked for before the EKF has one."""
        return mode.kind is not ModeKind.LAND and not self.ekf_ready(now_s - self.t0_s)

    def stream_message(self, msg_id: int, t_s: float) -> mavlink.MAVLink_message | None:
        """As every vehicle's, but nothing positional before the EKF is ready, and an
        estimator report (EKF_STATUS_REPORT, ESTIMATOR_STATUS) that says how far it has
        got; PX4's says constant-position mode while the vehicle rests on the ground."""
        if msg_id in ESTIMATOR_REPORTS:
            # Uninitialised for the first few seconds (IMU alignment), then aligning until
            # the position is ready.
            aligning = t_s >= min(EKF_ALIGN_S, 0.5 * self.ekf_boot_s)
            ready = self.ekf_ready(t_s)
            return estimator_report(
                msg_id, t_s, ready=ready, aligning=aligning, at_rest=self.landed
            )
        if not self.ekf_ready(t_s) and msg_id in POSITION_MESSAGES:
            return None
        return super().stream_message(msg_id, t_s)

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
        load_factor = thrust / self.hover_thrust
        if self.profile.name == "ardupilot" and int(self.params.get("ATC_ANGLE_BOOST")):
            load_factor *= angle_boost(self.snapshot.q_ned if self.snapshot else (1, 0, 0, 0))
        return Demand("attitude", q_ned=q, load_factor=load_factor)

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
    def _cmd_arm_disarm(self, p: list[float], now_s: float) -> CommandResult:
        # Unused parameters may be NaN (MAVSDK sends NaN for "reserved"); only param1
        # must be a valid arm (1) or disarm (0).
        if not math.isfinite(p[0]) or p[0] not in (0.0, 1.0):
            return mavlink.MAV_RESULT_DENIED, []
        arm = p[0] == 1.0
        if arm == self.armed:
            return mavlink.MAV_RESULT_ACCEPTED, []
        if arm and not self.ekf_ready(now_s - self.t0_s):
            # Pre-arm checks: no arming without a position estimate.
            log.info("system %d refuses to arm: EKF has no position yet", self.system_id)
            return self.profile.mode_refused_result, []
        if arm and now_s - self.t0_s < self.prearm_s:
            self.counters.arms_refused += 1
            return self.profile.mode_refused_result, []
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

    def _cmd_set_mode(self, p: list[float], now_s: float) -> CommandResult:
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
        if mode != self.mode and self._needs_position(mode, now_s):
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

    def _cmd_takeoff(self, p: list[float], now_s: float) -> CommandResult:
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

    def _cmd_rtl(self, p: list[float], now_s: float) -> CommandResult:
        return self._enter_kind(ModeKind.RTL, now_s)

    def _cmd_land(self, p: list[float], now_s: float) -> CommandResult:
        return self._enter_kind(ModeKind.LAND, now_s)

    def _enter_kind(self, kind: ModeKind, now_s: float) -> CommandResult:
        if not self.armed:
            return self.profile.mode_refused_result, []
        mode = next(m for m in self.profile.modes if m.kind is kind)
        if self.refuse_modes and mode != self.mode:
            self.counters.fault_refusals += 1
            return self.profile.mode_refused_result, []
        if mode != self.mode and self._needs_position(mode, now_s):
            return self.profile.mode_refused_result, []
        if mode != self.mode:
            self.set_mode(mode, now_s)
        return mavlink.MAV_RESULT_ACCEPTED, []

    def _cmd_capabilities(self, p: list[float], now_s: float) -> CommandResult:
        return mavlink.MAV_RESULT_ACCEPTED, [self.autopilot_version()]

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

    # ------------------------------------------------------------ streams
    def _on_request_data_stream(
        self, msg: mavlink.MAVLink_message, reply: Reply, now_s: float
    ) -> None:
        """ArduPilot's legacy stream request (no ack); the group's MAVn_* rate follows."""
        changed = request_data_stream(
            self.streams,
            int(msg.req_stream_id),
            int(msg.req_message_rate),
            int(msg.start_stop),
            now_s,
        )
        if not changed:
            self.counters.unhandled["REQUEST_DATA_STREAM(ignored)"] += 1
        for suffix, hz in changed:
            self.params.put(f"MAV1_{suffix}", hz)
