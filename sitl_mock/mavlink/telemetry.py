"""Telemetry messages built from one vehicle's snapshot of the world.

Conversions happen here, at the boundary: ENU metres -> geodetic (GLOBAL_POSITION_INT,
via ``frames.enu_to_geodetic``), ENU -> NED (LOCAL_POSITION_NED, velocities) and the
world's attitude -> NED/FRD Euler angles and quaternion. The local NED origin and home
of every vehicle is the scenario's geodetic origin (the arena centre on the ground), so
all vehicles share one local frame, as a fleet with a common EKF origin does.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from sitl_mock.mavlink.dialect import mavlink

__all__ = ["STREAMABLE", "Snapshot", "build_stream_message"]


@dataclass(frozen=True)
class Snapshot:
    """One vehicle's state after a world step, in the frames MAVLink uses."""

    pos_enu_m: tuple[float, float, float]
    vel_enu_m_s: tuple[float, float, float]
    rpy_ned_rad: tuple[float, float, float]
    rates_frd_rad_s: tuple[float, float, float]
    q_ned: tuple[float, float, float, float]  # (w, x, y, z), NED <- FRD
    lat_deg: float
    lon_deg: float
    alt_m: float  # WGS-84 ellipsoid height, reported as the MSL altitude
    home_lat_deg: float
    home_lon_deg: float
    home_alt_m: float
    # Landed (on the floor, at rest): EXTENDED_SYS_STATE says ON_GROUND. None: judged
    # from the height above the home altitude (0.5 m) and the vertical speed.
    on_ground: bool | None = None


def _ms(t_s: float) -> int:
    return int(t_s * 1000.0) & 0xFFFFFFFF


def _cm_s(v: float) -> int:
    return max(-32768, min(32767, round(v * 100.0)))


def global_position_int(s: Snapshot, t_s: float) -> mavlink.MAVLink_message:
    e, n, u = s.vel_enu_m_s
    hdg_cdeg = round(math.degrees(s.rpy_ned_rad[2]) * 100.0) % 36000
    return mavlink.MAVLink_global_position_int_message(
        _ms(t_s),
        round(s.lat_deg * 1e7),
        round(s.lon_deg * 1e7),
        round(s.alt_m * 1000.0),
        round(s.pos_enu_m[2] * 1000.0),
        _cm_s(n),
        _cm_s(e),
        _cm_s(-u),
        hdg_cdeg,
    )


def attitude(s: Snapshot, t_s: float) -> mavlink.MAVLink_message:
    r, p, y = s.rpy_ned_rad
    rr, pr, yr = s.rates_frd_rad_s
    return mavlink.MAVLink_attitude_message(_ms(t_s), r, p, y, rr, pr, yr)


def attitude_quaternion(s: Snapshot, t_s: float) -> mavlink.MAVLink_message:
    w, x, y, z = s.q_ned
    rr, pr, yr = s.rates_frd_rad_s
    return mavlink.MAVLink_attitude_quaternion_message(_ms(t_s), w, x, y, z, rr, pr, yr)


def local_position_ned(s: Snapshot, t_s: float) -> mavlink.MAVLink_message:
    e, n, u = s.pos_enu_m
    ve, vn, vu = s.vel_enu_m_s
    return mavlink.MAVLink_local_position_ned_message(_ms(t_s), n, e, -u, vn, ve, -vu)


# Gyro, accelerometer, magnetometer, absolute pressure, GPS, angular rate control,
# attitude stabilisation, yaw position, z/altitude control, xy position control, motor
# outputs, AHRS: what a healthy flying multicopter reports.
_SENSORS = 1 | 2 | 4 | 8 | 32 | 1024 | 2048 | 4096 | 8192 | 16384 | 32768 | 2097152


def sys_status(s: Snapshot, t_s: float) -> mavlink.MAVLink_message:
    del s, t_s
    return mavlink.MAVLink_sys_status_message(
        _SENSORS, _SENSORS, _SENSORS, 250, 16200, 1500, 90, 0, 0, 0, 0, 0, 0
    )


def extended_sys_state(s: Snapshot, t_s: float) -> mavlink.MAVLink_message:
    del t_s
    on_floor = (
        s.on_ground
        if s.on_ground is not None
        else s.pos_enu_m[2] <= 0.5 and abs(s.vel_enu_m_s[2]) < 0.1
    )
    landed = mavlink.MAV_LANDED_STATE_ON_GROUND if on_floor else mavlink.MAV_LANDED_STATE_IN_AIR
    return mavlink.MAVLink_extended_sys_state_message(mavlink.MAV_VTOL_STATE_UNDEFINED, landed)


def home_position(s: Snapshot, t_s: float) -> mavlink.MAVLink_message:
    return mavlink.MAVLink_home_position_message(
        round(s.home_lat_deg * 1e7),
        round(s.home_lon_deg * 1e7),
        round(s.home_alt_m * 1000.0),
        0.0,
        0.0,
        0.0,
        [1.0, 0.0, 0.0, 0.0],
        0.0,
        0.0,
        0.0,
        int(t_s * 1e6),
    )


# Message id -> builder: the messages SET_MESSAGE_INTERVAL and REQUEST_MESSAGE may name.
STREAMABLE = {
    mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: global_position_int,
    mavlink.MAVLINK_MSG_ID_ATTITUDE: attitude,
    mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: attitude_quaternion,
    mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: local_position_ned,
    mavlink.MAVLINK_MSG_ID_SYS_STATUS: sys_status,
    mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: extended_sys_state,
    mavlink.MAVLINK_MSG_ID_HOME_POSITION: home_position,
}


def build_stream_message(msg_id: int, s: Snapshot, t_s: float) -> mavlink.MAVLink_message:
    return STREAMABLE[msg_id](s, t_s)
