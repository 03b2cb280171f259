"""Frame conversions at the MAVLink boundary, and only there.

Inside the world everything is ENU (x east, y north, z up) with FLU bodies (x forward,
y left, z up). MAVLink speaks geodetic positions (GLOBAL_POSITION_INT), NED local frames
(LOCAL_POSITION_NED) and NED/FRD attitudes (ATTITUDE, SET_ATTITUDE_TARGET). The mock SITL
and the bridge both convert with these functions, so a round trip is exact by
construction and tested.

Geodesy is pymap3d's (WGS-84), never hand-written.
"""

from __future__ import annotations

import math

import numpy as np
import pymap3d
import torch

from swarmcore.scenario import OriginConfig

__all__ = [
    "attitude_ned_from_thrust_dir_np",
    "enu_to_geodetic",
    "enu_to_ned",
    "euler_ned_from_q",
    "geodetic_to_enu",
    "q_ned_from_thrust_dir",
    "q_ned_from_thrust_dir_np",
    "thrust_dir_yaw_from_q_ned",
    "thrust_dir_yaw_from_q_ned_np",
]

# ENU <-> NED swaps x and y and flips z; FLU <-> FRD flips y and z. Both are involutions:
# a rotation ENU <- FLU is W R B of the rotation R NED <- FRD (W and B those two swaps).


def enu_to_ned(v: torch.Tensor) -> torch.Tensor:
    """A vector ``(..., 3)`` in ENU as NED (and, the map being its own inverse, back)."""
    return torch.stack((v[..., 1], v[..., 0], -v[..., 2]), dim=-1)


def enu_to_geodetic(
    east_m: float, north_m: float, up_m: float, origin: OriginConfig
) -> tuple[float, float, float]:
    """Latitude, longitude (degrees) and ellipsoid height (m) of an ENU point."""
    lat, lon, alt = pymap3d.enu2geodetic(
        east_m, north_m, up_m, origin.lat_deg, origin.lon_deg, origin.alt_m
    )
    return float(lat), float(lon), float(alt)


def geodetic_to_enu(
    lat_deg: float, lon_deg: float, alt_m: float, origin: OriginConfig
) -> tuple[float, float, float]:
    """ENU coordinates (m) of a geodetic point, relative to ``origin``."""
    e, n, u = pymap3d.geodetic2enu(
        lat_deg, lon_deg, alt_m, origin.lat_deg, origin.lon_deg, origin.alt_m
    )
    return float(e), float(n), float(u)


def q_ned_from_thrust_dir(thrust_dir_enu: torch.Tensor, yaw_enu_rad: torch.Tensor) -> torch.Tensor:
    """The SET_ATTITUDE_TARGET quaternion that puts body z along ``thrust_dir_enu``
    (``(..., 3)`` and ``(...)``; ``(..., 4)`` in their dtype). Computed in numpy (see
    :func:`q_ned_from_thrust_dir_np`): a few small arrays per call, where torch's per-op
    overhead made this the largest part of a control tick."""
    q = q_ned_from_thrust_dir_np(
        thrust_dir_enu.detach().to(torch.float64).numpy(),
        yaw_enu_rad.detach().to(torch.float64).numpy(),
    )
    return torch.from_numpy(q).to(thrust_dir_enu.dtype)


def _r_ned_frd_np(thrust_dir_enu: np.ndarray, yaw_enu_rad: np.ndarray) -> tuple[np.ndarray, ...]:
    """The nine entries ``r00, r01, ... r22`` of the rotation NED <- FRD that puts body z
    along ``thrust_dir_enu``, numpy float64.

    Body x is the heading projected onto the plane normal to body z (as
    :func:`swarmcore.kinematics.body_axes`); ENU <- FLU becomes NED <- FRD by swapping
    rows x and y, negating row z and columns y and z.
    """
    z = np.asarray(thrust_dir_enu, dtype=np.float64)
    yaw = np.asarray(yaw_enu_rad, dtype=np.float64)
    hx, hy = np.cos(yaw), np.sin(yaw)
    dot = hx * z[..., 0] + hy * z[..., 1]
    x = np.stack((hx - dot * z[..., 0], hy - dot * z[..., 1], -dot * z[..., 2]), -1)
    x /= np.maximum(np.sqrt((x * x).sum(-1, keepdims=True)), 1e-9)
    y = np.cross(z, x)
    # r[i][j] of NED <- FRD, from the ENU <- FLU columns (x, y, z): W R B.
    return (
        *(x[..., 1], -y[..., 1], -z[..., 1]),
        *(x[..., 0], -y[..., 0], -z[..., 0]),
        *(-x[..., 2], y[..., 2], z[..., 2]),
    )


def _q_of_r_np(r: tuple[np.ndarray, ...]) -> np.ndarray:
    """Shepperd's method on :func:`_r_ned_frd_np`'s entries: ``(..., 4)``, ``w >= 0``."""
    r00, r01, r02, r10, r11, r12, r20, r21, r22 = r
    trace = r00 + r11 + r22
    cands = np.stack(
        (
            np.stack((1 + trace, r21 - r12, r02 - r20, r10 - r01), -1),
            np.stack((r21 - r12, 1 + r00 - r11 - r22, r01 + r10, r02 + r20), -1),
            np.stack((r02 - r20, r01 + r10, 1 - r00 + r11 - r22, r12 + r21), -1),
            np.stack((r10 - r01, r02 + r20, r12 + r21, 1 - r00 - r11 + r22), -1),
        ),
        -2,
    )
    pick = np.stack((trace, r00, r11, r22), -1).argmax(-1)
    q = np.take_along_axis(cands, pick[..., None, None], -2)[..., 0, :]
    q /= np.sqrt((q * q).sum(-1, keepdims=True))
    return np.where(q[..., :1] < 0, -q, q)


def q_ned_from_thrust_dir_np(thrust_dir_enu: np.ndarray, yaw_enu_rad: np.ndarray) -> np.ndarray:
    """The attitude quaternion NED <- FRD ``(w, x, y, z)`` of body axes
    ``body_axes(thrust_dir, yaw)`` (:mod:`swarmcore.kinematics`), numpy float64, ``(..., 4)``."""
    return _q_of_r_np(_r_ned_frd_np(thrust_dir_enu, yaw_enu_rad))


def attitude_ned_from_thrust_dir_np(
    thrust_dir_enu: np.ndarray, yaw_enu_rad: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """The quaternion ``(..., 4)`` of :func:`q_ned_from_thrust_dir_np` and the ZYX Euler
    angles ``(..., 3)`` (roll, pitch, yaw) of :func:`euler_ned_from_q`, numpy float64,
    both from one rotation matrix (a mock's ATTITUDE and ATTITUDE_QUATERNION of a step:
    no quaternion-to-matrix round trip)."""
    r = _r_ned_frd_np(thrust_dir_enu, yaw_enu_rad)
    return _q_of_r_np(r), _rpy_of_r_np(r)


def _q_to_r_np(q_ned_frd: np.ndarray) -> tuple[np.ndarray, ...]:
    """The nine entries ``r00 ... r22`` of the rotation NED <- FRD of a quaternion
    ``(w, x, y, z)`` (normalised first), numpy float64."""
    q = np.asarray(q_ned_frd, dtype=np.float64)
    q = q / np.maximum(np.sqrt((q * q).sum(-1, keepdims=True)), 1e-12)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return (
        *(1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)),
        *(2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)),
        *(2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)),
    )


def _rpy_of_r_np(r: tuple[np.ndarray, ...]) -> np.ndarray:
    """ZYX Euler angles ``(..., 3)`` (roll, pitch, yaw) of a rotation's nine entries."""
    r00, _r01, _r02, r10, _r11, _r12, r20, r21, r22 = r
    return np.stack(
        (np.arctan2(r21, r22), np.arcsin(np.clip(-r20, -1.0, 1.0)), np.arctan2(r10, r00)), -1
    )


def thrust_dir_yaw_from_q_ned(q_ned_frd: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Thrust direction (ENU, body z up) and heading (ENU yaw) of an attitude quaternion,
    in its dtype; computed in numpy (:func:`thrust_dir_yaw_from_q_ned_np`)."""
    d, yaw = thrust_dir_yaw_from_q_ned_np(q_ned_frd.detach().to(torch.float64).numpy())
    dtype = q_ned_frd.dtype
    return torch.from_numpy(d).to(dtype), torch.from_numpy(np.asarray(yaw)).to(dtype)


def thrust_dir_yaw_from_q_ned_np(q_ned_frd: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`thrust_dir_yaw_from_q_ned` in numpy float64: ``(..., 3)`` and ``(...)``.

    Of the rotation NED <- FRD only what the answer needs: its column z (the body's down
    axis, thrust along minus it) and column x (the nose), mapped to ENU."""
    r00, _r01, r02, r10, _r11, r12, _r20, _r21, r22 = _q_to_r_np(q_ned_frd)
    # ENU <- FLU is W R B: east from north's row, up from minus down's; FLU's z is -FRD's.
    thrust_dir = np.stack((-r12, -r02, r22), -1)
    return thrust_dir, np.arctan2(r00, r10)


def euler_ned_from_q(q_ned_frd: torch.Tensor) -> torch.Tensor:
    """``(roll, pitch, yaw)`` NED/FRD ZYX Euler angles (radians), as ATTITUDE reports them,
    in the quaternion's dtype (computed in numpy float64)."""
    r = _q_to_r_np(q_ned_frd.detach().to(torch.float64).numpy())
    return torch.from_numpy(_rpy_of_r_np(r)).to(q_ned_frd.dtype)


def yaw_enu_to_ned(yaw_enu_rad: float) -> float:
    """ENU yaw (counter-clockwise from east) as NED yaw (clockwise from north)."""
    return (math.pi / 2 - yaw_enu_rad + math.pi) % (2 * math.pi) - math.pi
