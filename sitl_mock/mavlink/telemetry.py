"""Telemetry messages built from one vehicle's snapshot of the world.

Conversions happen here, at the boundary: ENU metres -> geodetic (GLOBAL_POSITION_INT,
via ``frames.enu_to_geodetic``), ENU -> NED (LOCAL_POSITION_NED, velocities) and the
world's attitude -> NED/FRD Euler angles and quaternion. The local NED origin and home
of every vehicle is the scenario's geodetic origin (the arena centre on the ground), so
all vehicles share one local frame, as a fleet with a common EKF origin does.
:func:`world_snapshots` takes every vehicle's :class:`Snapshot` from the world after a
step (one vectorised geodetic conversion for the fleet).
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import pymap3d
import torch

from sitl_mock.mavlink.dialect import mavlink
from sitl_mock.mavlink.geodetic import EnuToGeodetic
from swarmcore.frames import attitude_ned_from_thrust_dir_np
from swarmcore.scenario import OriginConfig
from swarmcore.world import BatchedWorld

__all__ = [
    "EKF_FLAGS_ALIGNING",
    "EKF_FLAGS_READY",
    "POSITION_MESSAGES",
    "STREAMABLE",
    "Snapshot",
    "build_stream_message",
    "ekf_status_report",
    "shifted",
    "world_snapshots",
]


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


# EKF_STATUS_REPORT flags of a healthy, GPS-aided EKF (attitude, horizontal and vertical
# velocity, relative and absolute horizontal position, absolute vertical position, and
# the predicted horizontal positions ArduPilot's pre-arm checks look for).
EKF_FLAGS_READY = (
    mavlink.EKF_ATTITUDE
    | mavlink.EKF_VELOCITY_HORIZ
    | mavlink.EKF_VELOCITY_VERT
    | mavlink.EKF_POS_HORIZ_REL
    | mavlink.EKF_POS_HORIZ_ABS
    | mavlink.EKF_POS_VERT_ABS
    | mavlink.EKF_PRED_POS_HORIZ_REL
    | mavlink.EKF_PRED_POS_HORIZ_ABS
)
# Before GPS aiding: attitude and height only, in constant-position mode.
EKF_FLAGS_ALIGNING = (
    mavlink.EKF_ATTITUDE
    | mavlink.EKF_VELOCITY_VERT
    | mavlink.EKF_POS_VERT_ABS
    | mavlink.EKF_CONST_POS_MODE
)


# PX4's ESTIMATOR_STATUS flags (ESTIMATOR_STATUS_FLAGS, the same bits), as EKF2's
# Ekf::get_ekf_soln_status() sets them with GNSS fused: the ready set plus a valid height
# above ground; at rest it also reports CONST_POS_MODE (``vehicle_at_rest`` counts), so a
# stock PX4 on the ground reports 0x03ff.
PX4_ESTIMATOR_FLAGS_FLYING = EKF_FLAGS_READY | mavlink.ESTIMATOR_POS_VERT_AGL
PX4_ESTIMATOR_FLAGS_AT_REST = PX4_ESTIMATOR_FLAGS_FLYING | mavlink.ESTIMATOR_CONST_POS_MODE


def estimator_status(flags: int, t_s: float) -> mavlink.MAVLink_message:
    """ESTIMATOR_STATUS (PX4) with ``flags``; test ratios of a healthy filter."""
    return mavlink.MAVLink_estimator_status_message(
        int(t_s * 1e6), flags, 0.1, 0.1, 0.1, 0.1, 0.0, 0.0, 0.5, 0.8
    )


def estimator_flying(s: Snapshot, t_s: float) -> mavlink.MAVLink_message:
    del s
    return estimator_status(PX4_ESTIMATOR_FLAGS_FLYING, t_s)


def ekf_status_report(flags: int) -> mavlink.MAVLink_message:
    """EKF_STATUS_REPORT with ``flags`` (small variances: a healthy filter)."""
    return mavlink.MAVLink_ekf_status_report_message(flags, 0.05, 0.05, 0.05, 0.05, 0.0, 0.0)


#: The estimator's reports: ArduPilot's EKF_STATUS_REPORT, PX4's ESTIMATOR_STATUS.
ESTIMATOR_REPORTS = frozenset(
    {mavlink.MAVLINK_MSG_ID_EKF_STATUS_REPORT, mavlink.MAVLINK_MSG_ID_ESTIMATOR_STATUS}
)


def estimator_report(
    msg_id: int, t_s: float, *, ready: bool, aligning: bool, at_rest: bool
) -> mavlink.MAVLink_message:
    """The estimator's report ``msg_id`` (one of :data:`ESTIMATOR_REPORTS`): uninitialised,
    then ``aligning`` (attitude and height only, no GPS aiding), then ``ready``; PX4's
    says constant-position mode while the vehicle is ``at_rest``."""
    if ready:
        flags = EKF_FLAGS_READY
        if msg_id == mavlink.MAVLINK_MSG_ID_ESTIMATOR_STATUS:
            flags = PX4_ESTIMATOR_FLAGS_AT_REST if at_rest else PX4_ESTIMATOR_FLAGS_FLYING
    else:
        flags = EKF_FLAGS_ALIGNING if aligning else mavlink.EKF_UNINITIALIZED
    if msg_id == mavlink.MAVLINK_MSG_ID_ESTIMATOR_STATUS:
        return estimator_status(flags, t_s)
    return ekf_status_report(flags)


def ekf_ready_report(s: Snapshot, t_s: float) -> mavlink.MAVLink_message:
    del s, t_s
    return ekf_status_report(EKF_FLAGS_READY)


def system_time(s: Snapshot, t_s: float) -> mavlink.MAVLink_message:
    del s
    return mavlink.MAVLink_system_time_message(0, _ms(t_s))  # no GPS time: unix time 0


# Message id -> builder: the messages SET_MESSAGE_INTERVAL and REQUEST_MESSAGE may name.
STREAMABLE = {
    mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: global_position_int,
    mavlink.MAVLINK_MSG_ID_ATTITUDE: attitude,
    mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: attitude_quaternion,
    mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: local_position_ned,
    mavlink.MAVLINK_MSG_ID_SYS_STATUS: sys_status,
    mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: extended_sys_state,
    mavlink.MAVLINK_MSG_ID_HOME_POSITION: home_position,
    mavlink.MAVLINK_MSG_ID_EKF_STATUS_REPORT: ekf_ready_report,
    mavlink.MAVLINK_MSG_ID_ESTIMATOR_STATUS: estimator_flying,
    mavlink.MAVLINK_MSG_ID_SYSTEM_TIME: system_time,
}
#: What a vehicle reports only once its EKF has a position (and home).
POSITION_MESSAGES = frozenset(
    {
        mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
        mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
        mavlink.MAVLINK_MSG_ID_HOME_POSITION,
    }
)


def build_stream_message(msg_id: int, s: Snapshot, t_s: float) -> mavlink.MAVLink_message:
    return STREAMABLE[msg_id](s, t_s)


@functools.lru_cache(maxsize=16)
def _to_geodetic(lat0_deg: float, lon0_deg: float, h0_m: float) -> EnuToGeodetic:
    return EnuToGeodetic(lat0_deg, lon0_deg, h0_m)


def world_snapshots(
    w: BatchedWorld,
    origin: OriginConfig,
    prev_rpy: np.ndarray | None,
    landed: Callable[[int, float, float], bool],
) -> tuple[list[Snapshot], np.ndarray]:
    """Every vehicle's snapshot (pursuers, then evaders) of episode 0 of ``w``, and the
    Euler angles to pass back next step (body rates are their differences).

    ``landed(k, up_m, speed_m_s)``: the land detector of vehicle ``k`` (it may keep
    state: it is called once per vehicle per step). The attitude is numpy float64 from
    one rotation matrix (quaternion and Euler angles): a few small arrays, where torch's
    per-op cost made the snapshot a seventh of a lockstep engagement.
    """
    dirs = torch.cat((w.p_dir[0], w.e_dir[0])).double().numpy()
    yaws = torch.cat((w.p_yaw[0], w.e_yaw[0])).double().numpy()
    q, rpy = attitude_ned_from_thrust_dir_np(dirs, yaws)
    if prev_rpy is None:
        rates = np.zeros_like(rpy)
    else:
        rates = (np.remainder(rpy - prev_rpy + math.pi, 2 * math.pi) - math.pi) / w.dt_s
    if w.multirotor is not None:  # its own body rates, FLU to FRD
        n_p = len(w.p_pos[0])
        rates[:n_p] = w.multirotor.rates_rad_s[0].double().numpy() * (1.0, -1.0, -1.0)
    pos_t = torch.cat((w.p_pos[0], w.e_pos[0])).double().numpy()
    # pymap3d's arithmetic on arrays: one vectorised WGS-84 conversion per step, not one
    # per vehicle, the origin's part kept (``geodetic``: bit for bit pymap3d's).
    to_geodetic = _to_geodetic(origin.lat_deg, origin.lon_deg, origin.alt_m)
    lat_a, lon_a, alt_a = to_geodetic(pos_t[:, 0], pos_t[:, 1], pos_t[:, 2])
    geo = np.stack((lat_a, lon_a, alt_a), axis=-1).tolist()
    pos = pos_t.tolist()
    vel = torch.cat((w.p_vel[0], w.e_vel[0])).tolist()
    q_l, rpy_l, rates_l = q.tolist(), rpy.tolist(), rates.tolist()
    out = []
    for k in range(len(pos)):
        e, n, u = pos[k]
        lat, lon, alt = geo[k]
        out.append(
            Snapshot(
                pos_enu_m=(e, n, u),
                vel_enu_m_s=tuple(vel[k]),
                rpy_ned_rad=tuple(rpy_l[k]),
                rates_frd_rad_s=tuple(rates_l[k]),
                q_ned=tuple(q_l[k]),
                lat_deg=lat,
                lon_deg=lon,
                alt_m=alt,
                home_lat_deg=origin.lat_deg,
                home_lon_deg=origin.lon_deg,
                home_alt_m=origin.alt_m,
                on_ground=landed(k, u, math.sqrt(sum(c * c for c in vel[k]))),
            )
        )
    return out, rpy


def shifted(snap: Snapshot, de_m: float, dn_m: float, origin: OriginConfig) -> Snapshot:
    """The snapshot a glitched GPS reports: moved horizontally, geodetic recomputed."""
    e, n, u = snap.pos_enu_m
    lat, lon, alt = pymap3d.enu2geodetic(
        e + de_m, n + dn_m, u, origin.lat_deg, origin.lon_deg, origin.alt_m
    )
    return dataclasses.replace(
        snap,
        pos_enu_m=(e + de_m, n + dn_m, u),
        lat_deg=float(lat),
        lon_deg=float(lon),
        alt_m=float(alt),
    )
