"""What differs between PX4 and ArduPilot Copter, as the mock emulates them.

Each profile names its flight modes (how they are encoded in HEARTBEAT.custom_mode and
requested with MAV_CMD_DO_SET_MODE), what each mode makes the mock vehicle do, its
parameters, and how it answers what it refuses. The vehicle logic in ``vehicle.py`` is
shared; only these tables differ.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass
from typing import Literal

from sitl_mock.mavlink.dialect import mavlink
from sitl_mock.mavlink.params import INT8, INT16, INT32, ParamSpec

__all__ = ["ARDUPILOT", "PX4", "AutopilotProfile", "FlightMode", "ModeKind", "profile_named"]


class ModeKind(enum.Enum):
    HOLD = "hold"  # position hold where the mode was entered (PX4 AUTO.LOITER, Copter LOITER)
    EXTERNAL = "external"  # attitude setpoints from a companion / GCS (OFFBOARD, GUIDED)
    RTL = "rtl"  # back above home at the current altitude, then hold
    LAND = "land"  # straight down to the floor
    TAKEOFF = "takeoff"  # climb over the take-off point to the take-off altitude, then hold
    REFUSED = "refused"  # a real mode that the mock (no RC, no mission) must refuse in flight


@dataclass(frozen=True)
class FlightMode:
    name: str
    custom_mode: int
    kind: ModeKind


def _px4(main: int, sub: int = 0) -> int:
    # PX4 packs main mode and sub mode into the upper bytes of custom_mode.
    return (main << 16) | (sub << 24)


@dataclass(frozen=True)
class AutopilotProfile:
    name: Literal["px4", "ardupilot"]
    autopilot_id: int
    modes: tuple[FlightMode, ...]
    initial_mode: str
    hold_mode: str  # where a setpoint-loss failsafe goes (PX4) / what BRAKE-like holds use
    hover_param: str
    setpoint_timeout_param: str
    flight_sw_version: int
    # PX4 refuses an OFFBOARD switch unless setpoints arrived within the last 0.5 s.
    external_needs_stream: bool
    # PX4 leaves OFFBOARD on setpoint loss; ArduPilot stays in GUIDED and levels off.
    loss_switches_to_hold: bool
    mode_refused_result: int
    unknown_mode_result: int  # a DO_SET_MODE naming no mode of this autopilot
    disarm_in_air_result: int
    bytewise_int_params: bool
    # MAV_CMD_NAV_TAKEOFF refused (disarmed, in the air, wrong mode): PX4 DENIED, Copter FAILED.
    takeoff_refused_result: int
    # MAV_CMD_NAV_TAKEOFF param7: PX4 reads an AMSL altitude, Copter metres above home.
    takeoff_alt_amsl: bool
    # Copter takes off only in GUIDED (a GUIDED sub mode); PX4 enters AUTO.TAKEOFF.
    takeoff_in_external: bool
    climb_speed_param: str  # the take-off climb rate
    climb_speed_scale: float  # parameter units to m/s
    # Simulated seconds from power-on until the EKF reports a position (and home), on a
    # cold start (``MockSitl(streams="on-request")``, a stock vehicle). ArduCopter: about
    # 40 s, measured on ArduCopter SITL (master, July 2025) in the report of issue 14
    # ("positions appear only when the EKF has an origin, about 40 s of simulated time").
    # PX4 (SIH) booted and streamed from a cold start in the same report; its default
    # profile streams at once and reports a position from boot (0 s).
    cold_boot_ekf_s: float
    tilt_param: str  # the tilt limit a ground station reads (ATC_ANGLE_MAX, MPC_TILTMAX_AIR)
    # The estimator's report: PX4 streams ESTIMATOR_STATUS (1 Hz on an onboard link,
    # mavlink_main.cpp MAVLINK_MODE_ONBOARD) and has no EKF_STATUS_REPORT; ArduPilot has
    # EKF_STATUS_REPORT (in its EXTRA3 group) and no ESTIMATOR_STATUS.
    estimator_msg_id: int
    # Streams sent unasked besides the mock's defaults, by message name and Hz.
    extra_rates_hz: tuple[tuple[str, float], ...]
    # SET_MESSAGE_INTERVAL / REQUEST_MESSAGE naming a message this autopilot has no stream
    # for: PX4 answers FAILED (MavlinkReceiver::set_message_interval finds no stream),
    # ArduPilot DENIED (GCS_MAVLINK::set_message_interval: "No ap_message for mavlink id").
    unknown_stream_result: int

    @property
    def unstreamable(self) -> frozenset[int]:
        """Message ids the mock can build that this autopilot does not send."""
        return frozenset(
            {mavlink.MAVLINK_MSG_ID_EKF_STATUS_REPORT, mavlink.MAVLINK_MSG_ID_ESTIMATOR_STATUS}
            - {self.estimator_msg_id}
        )

    def mode_named(self, name: str) -> FlightMode:
        for m in self.modes:
            if m.name == name:
                return m
        raise KeyError(name)

    def mode_from_command(self, base_mode: float, p2: float, p3: float) -> FlightMode | None:
        """The mode a MAV_CMD_DO_SET_MODE asks for, or None if it names no mode."""
        if not all(math.isfinite(v) for v in (base_mode, p2, p3)):
            return None
        if not int(base_mode) & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return None
        custom = _px4(int(p2), int(p3)) if self.name == "px4" else int(p2)
        for m in self.modes:
            if m.custom_mode == custom:
                return m
        return None

    def params(
        self, system_id: int, hover_thrust: float, tilt_max_deg: float = 45.0
    ) -> list[ParamSpec]:
        """The parameters a vehicle of this autopilot answers (names as of 2025)."""
        if self.name == "px4":
            return [
                ParamSpec("MPC_THR_HOVER", hover_thrust, 0.1, 0.8),
                # Tilt limit in flight (deg, default 45) and thrust curve (0: linear).
                ParamSpec("MPC_TILTMAX_AIR", tilt_max_deg, 20.0, 89.0),
                ParamSpec("THR_MDL_FAC", 0.0, 0.0, 1.0),
                ParamSpec("COM_OF_LOSS_T", 1.0, 0.0, 60.0),
                ParamSpec("MPC_TKO_SPEED", 1.5, 1.0, 5.0),
                ParamSpec("MIS_TAKEOFF_ALT", 2.5, -1.0, 80.0),
                ParamSpec("MAV_SYS_ID", system_id, 1, 255, INT32, read_only=True),
                ParamSpec("MAV_TYPE", mavlink.MAV_TYPE_QUADROTOR, 0, 255, INT32, read_only=True),
            ]
        # ArduPilot 4.7 (master since May 2025) renamed SYSID_THISMAV to MAV_SYSID and
        # the SRn_* stream rates to MAVn_* (libraries/GCS_MAVLink/GCS.cpp,
        # GCS_MAVLink_Parameters.cpp); Copter's default rate of every group is 0 Hz.
        # A set takes effect at the next boot (@RebootRequired), so it changes no stream.
        groups = ("RAW_SENS", "EXT_STAT", "RC_CHAN", "RAW_CTRL", "POSITION", "EXTRA1")
        streams = [
            ParamSpec(f"MAV1_{suffix}", 0, 0, 50, INT16)
            for suffix in (*groups, "EXTRA2", "EXTRA3", "PARAMS", "ADSB")
        ]
        return [
            ParamSpec("MOT_THST_HOVER", hover_thrust, 0.125, 0.6875),
            # Thrust curve expo (AP_MotorsMulticopter, default 0.65) and the lean angle
            # limit: Copter 4.7 renamed ANGLE_MAX (centi-degrees, 1000-8000) to
            # ATC_ANGLE_MAX (degrees, 10-80; QGroundControl's 4.7 remap table pairs them).
            ParamSpec("MOT_THST_EXPO", 0.65, -1.0, 1.0),
            ParamSpec("ATC_ANGLE_MAX", tilt_max_deg, 10.0, 80.0),
            # GUIDED's attitude control boosts its thrust by 1 / cos(current lean) while
            # this is on (AC_AttitudeControl_Multi::get_throttle_boosted; default 1).
            ParamSpec("ATC_ANGLE_BOOST", 1, 0, 1, INT8),
            ParamSpec("GUID_TIMEOUT", 3.0, 0.1, 5.0),
            # Bit 3 (8): SET_ATTITUDE_TARGET thrust is thrust, not a climb rate.
            ParamSpec("GUID_OPTIONS", 0, 0, 4095, INT32),
            ParamSpec("WPNAV_SPEED_UP", 250.0, 10.0, 1000.0),
            ParamSpec("WPNAV_SPEED_DN", 150.0, 10.0, 500.0),
            ParamSpec("MAV_SYSID", system_id, 1, 255, INT16, read_only=True),
            ParamSpec("MAV_GCS_SYSID", 255, 1, 255, INT16),
            *streams,
        ]


PX4 = AutopilotProfile(
    name="px4",
    autopilot_id=mavlink.MAV_AUTOPILOT_PX4,
    modes=(
        FlightMode("MANUAL", _px4(1), ModeKind.REFUSED),
        FlightMode("ALTCTL", _px4(2), ModeKind.REFUSED),
        FlightMode("POSCTL", _px4(3), ModeKind.REFUSED),
        FlightMode("AUTO.TAKEOFF", _px4(4, 2), ModeKind.TAKEOFF),
        FlightMode("AUTO.LOITER", _px4(4, 3), ModeKind.HOLD),
        FlightMode("AUTO.MISSION", _px4(4, 4), ModeKind.REFUSED),
        FlightMode("AUTO.RTL", _px4(4, 5), ModeKind.RTL),
        FlightMode("AUTO.LAND", _px4(4, 6), ModeKind.LAND),
        FlightMode("ACRO", _px4(5), ModeKind.REFUSED),
        FlightMode("OFFBOARD", _px4(6), ModeKind.EXTERNAL),
        FlightMode("STABILIZED", _px4(7), ModeKind.REFUSED),
    ),
    initial_mode="AUTO.LOITER",
    hold_mode="AUTO.LOITER",
    hover_param="MPC_THR_HOVER",
    setpoint_timeout_param="COM_OF_LOSS_T",
    flight_sw_version=(1 << 24) | (15 << 16) | (0 << 8) | 255,
    external_needs_stream=True,
    loss_switches_to_hold=True,
    # PX4's commander answers a denied mode transition with TEMPORARILY_REJECTED.
    mode_refused_result=mavlink.MAV_RESULT_TEMPORARILY_REJECTED,
    unknown_mode_result=mavlink.MAV_RESULT_DENIED,
    disarm_in_air_result=mavlink.MAV_RESULT_DENIED,
    bytewise_int_params=True,
    takeoff_refused_result=mavlink.MAV_RESULT_DENIED,
    takeoff_alt_amsl=True,
    takeoff_in_external=False,
    climb_speed_param="MPC_TKO_SPEED",
    climb_speed_scale=1.0,
    cold_boot_ekf_s=0.0,
    tilt_param="MPC_TILTMAX_AIR",
    estimator_msg_id=mavlink.MAVLINK_MSG_ID_ESTIMATOR_STATUS,
    extra_rates_hz=(("ESTIMATOR_STATUS", 1.0),),
    unknown_stream_result=mavlink.MAV_RESULT_FAILED,
)

ARDUPILOT = AutopilotProfile(
    name="ardupilot",
    autopilot_id=mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA,
    modes=(
        FlightMode("STABILIZE", 0, ModeKind.REFUSED),
        FlightMode("ACRO", 1, ModeKind.REFUSED),
        FlightMode("ALT_HOLD", 2, ModeKind.REFUSED),
        FlightMode("AUTO", 3, ModeKind.REFUSED),
        FlightMode("GUIDED", 4, ModeKind.EXTERNAL),
        FlightMode("LOITER", 5, ModeKind.HOLD),
        FlightMode("RTL", 6, ModeKind.RTL),
        FlightMode("LAND", 9, ModeKind.LAND),
        FlightMode("POSHOLD", 16, ModeKind.HOLD),
        FlightMode("BRAKE", 17, ModeKind.HOLD),
        FlightMode("GUIDED_NOGPS", 20, ModeKind.EXTERNAL),
        FlightMode("SMART_RTL", 21, ModeKind.RTL),
    ),
    initial_mode="LOITER",
    hold_mode="BRAKE",
    hover_param="MOT_THST_HOVER",
    setpoint_timeout_param="GUID_TIMEOUT",
    flight_sw_version=(4 << 24) | (5 << 16) | (7 << 8) | 255,
    external_needs_stream=False,
    loss_switches_to_hold=False,
    # ArduPilot answers any failed mode change or arming change with FAILED.
    mode_refused_result=mavlink.MAV_RESULT_FAILED,
    unknown_mode_result=mavlink.MAV_RESULT_FAILED,
    disarm_in_air_result=mavlink.MAV_RESULT_FAILED,
    bytewise_int_params=False,
    takeoff_refused_result=mavlink.MAV_RESULT_FAILED,
    takeoff_alt_amsl=False,
    takeoff_in_external=True,
    climb_speed_param="WPNAV_SPEED_UP",
    climb_speed_scale=0.01,
    cold_boot_ekf_s=40.0,
    tilt_param="ATC_ANGLE_MAX",
    estimator_msg_id=mavlink.MAVLINK_MSG_ID_EKF_STATUS_REPORT,
    extra_rates_hz=(),
    unknown_stream_result=mavlink.MAV_RESULT_DENIED,
)


def profile_named(name: str) -> AutopilotProfile:
    if name == "px4":
        return PX4
    if name == "ardupilot":
        return ARDUPILOT
    raise KeyError(name)
