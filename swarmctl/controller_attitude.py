"""The SET_ATTITUDE_TARGET a multirotor autopilot can follow, from the policy's actions.

An action is ``(elevation, azimuth, a_n)``: the thrust direction (ENU) and the thrust as a
multiple of the weight. :func:`attitude_targets` turns a ``(Np, 3)`` batch into the
setpoints' quaternions (NED <- FRD) and thrusts, in numpy, closed form (the tick's budget).

The heading is held, not tied to the thrust azimuth ``a_psi``: each pursuer keeps the
heading it had when its setpoint stream started (``Controller.start_streaming``), and the
thrust direction is made by roll and pitch about it: the quaternion is the ZYX (yaw, pitch,
roll) Euler rotation with yaw the held heading, so the Euler yaw an autopilot reads from it
(``Quaternion::to_euler``, PX4's ``Eulerf``) is that heading whatever the tilt. Both
autopilots slew yaw slowly (ArduPilot's ``AC_AttitudeControl::input_quaternion`` shapes each
body axis to its ``ATC_RATE_*_MAX`` / ``ATC_ACCEL_*_MAX``, and
``attitude_controller_run_quat`` cuts the yaw correction while the thrust vector is more
than 30 degrees off; PX4's ``mc_att_control`` weighs yaw by ``MC_YAW_WEIGHT`` and limits it
to ``MC_YAWRATE_MAX``), so a setpoint whose yaw follows the thrust azimuth asks for a half
turn at every reversal of the thrust, and the vehicle flies its roll and pitch about a
heading it has not reached: the thrust points elsewhere. With the heading held no yaw is
ever asked for, and any thrust direction within the tilt limit is reached by roll and pitch
alone. (Slewing within the yaw rate would buy nothing: the policy observes no heading, and
the thrust vector, which is all it commands, is independent of it.)
``Controller.heading_mode = "thrust"`` restores the old mapping for comparison
(``bench/bench_attitude.py``).

Thrust: a thrust-to-weight ratio ``a_n`` becomes ``a_n * hover`` with the vehicle's
``MOT_THST_HOVER`` / ``MPC_THR_HOVER``. Both autopilots take the setpoint's thrust as
*linear* in thrust and linearise to the motors themselves (ArduPilot's
``AP_MotorsMulticopter::thrust_to_actuator`` with ``MOT_THST_EXPO``, PX4's
``FunctionMotors`` with ``THR_MDL_FAC``), and their hover values are in those linear units,
so the bridge applies no curve of its own. ArduPilot in GUIDED passes the thrust to
``set_throttle_out(thrust, apply_angle_boost=true)``, which divides it by the cosine of the
target tilt when ``ATC_ANGLE_BOOST`` is on (its default): for such a vehicle the bridge
multiplies by that cosine first (``Controller.set_angle_boost``), so the thrust along body z
is the one commanded. PX4 reads the thrust as body-z collective (no boost).
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["attitude_targets", "q_ned_from_thrust_heading"]


def q_ned_from_thrust_heading(
    thrust_dir_enu: np.ndarray, heading_enu_rad: np.ndarray
) -> np.ndarray:
    """``(..., 4)`` quaternions NED <- FRD (w, x, y, z) whose body z points against
    ``thrust_dir_enu`` (unit, up-going) and whose ZYX Euler yaw is ``heading_enu_rad``:
    the roll and pitch about that heading that tilt the thrust there."""
    t = np.asarray(thrust_dir_enu, dtype=np.float64)
    yaw = math.pi / 2 - np.asarray(heading_enu_rad, dtype=np.float64)  # NED yaw
    # Body z (down) in NED is -thrust: (-t_north, -t_east, t_up) = (-t_y, -t_x, t_z).
    cy, sy = np.cos(yaw), np.sin(yaw)
    zn, ze, zd = -t[..., 1], -t[..., 0], t[..., 2]
    # Rz(-yaw) @ z_body = (cos r sin p, -sin r, cos r cos p)
    vx = cy * zn + sy * ze
    vy = -sy * zn + cy * ze
    roll = -np.arcsin(np.clip(vy, -1.0, 1.0))
    pitch = np.arctan2(vx, zd)
    cr, sr = np.cos(roll / 2), np.sin(roll / 2)
    cp, sp = np.cos(pitch / 2), np.sin(pitch / 2)
    ch, sh = np.cos(yaw / 2), np.sin(yaw / 2)
    q = np.stack(
        (
            cr * cp * ch + sr * sp * sh,
            sr * cp * ch - cr * sp * sh,
            cr * sp * ch + sr * cp * sh,
            cr * cp * sh - sr * sp * ch,
        ),
        -1,
    )
    return np.where(q[..., :1] < 0, -q, q)


def _q_one(elev: float, azim: float, heading: float) -> tuple[float, float, float, float]:
    """:func:`q_ned_from_thrust_heading` of one action's thrust direction, in Python floats:
    the same formula step for step (``math`` in place of numpy's ufuncs)."""
    c = math.cos(elev)
    tx, ty, tz = c * math.cos(azim), c * math.sin(azim), math.sin(elev)
    yaw = math.pi / 2 - heading
    cy, sy = math.cos(yaw), math.sin(yaw)
    zn, ze, zd = -ty, -tx, tz
    vx = cy * zn + sy * ze
    vy = -sy * zn + cy * ze
    roll = -math.asin(min(max(vy, -1.0), 1.0))
    pitch = math.atan2(vx, zd)
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    ch, sh = math.cos(yaw / 2), math.sin(yaw / 2)
    w = cr * cp * ch + sr * sp * sh
    x = sr * cp * ch - cr * sp * sh
    y = cr * sp * ch + sr * cp * sh
    z = cr * cp * sh - sr * sp * ch
    return (-w, -x, -y, -z) if w < 0 else (w, x, y, z)


#: Below this many actions :func:`attitude_targets` computes in Python floats: at five
#: pursuers numpy's per-call cost (some 50 calls on arrays of five) is most of the
#: tick's send (about 0.2 ms here against 0.03 ms), at two hundred numpy is the faster.
SCALAR_BELOW = 16


def attitude_targets(
    act: np.ndarray, hover: np.ndarray, heading_rad: np.ndarray, angle_boost: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """SET_ATTITUDE_TARGET's quaternions and thrusts of ``(Np, 3)`` actions
    ``(elevation, azimuth, a_n)``: thrust direction about ``heading_rad`` (ENU,
    :func:`q_ned_from_thrust_heading`); thrust ``a_n * hover``, times the cosine of the
    tilt (the sine of the elevation) where the autopilot boosts by its inverse
    (``angle_boost``), clamped to 0..1: ``(Np, 4)`` and ``(Np,)`` float64."""
    theta, psi = act[:, 0], act[:, 1]
    s = np.sin(theta)
    if len(act) < SCALAR_BELOW:
        heading = np.broadcast_to(heading_rad, theta.shape).tolist()
        rows = zip(theta.tolist(), psi.tolist(), heading, strict=True)
        q = np.array([_q_one(e, a, h) for e, a, h in rows], dtype=np.float64).reshape(-1, 4)
    else:
        c = np.cos(theta)
        thrust_dir = np.stack((c * np.cos(psi), c * np.sin(psi), s), -1)
        q = q_ned_from_thrust_heading(thrust_dir, heading_rad)
    thrust = act[:, 2] * hover * np.where(angle_boost, s, 1.0)
    return q, np.minimum(np.maximum(thrust, 0.0), 1.0)
