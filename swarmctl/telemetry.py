"""Telemetry: the latest position, velocity and attitude of every vehicle, in ENU.

GLOBAL_POSITION_INT (geodetic, NED velocities in cm/s) and ATTITUDE (NED/FRD Euler
angles) are converted once, on receipt, into the world frame the policy was trained in:
ENU positions relative to the scenario's geodetic origin (``swarmcore.frames``' pymap3d
conversion, its origin's part kept: :class:`GeodeticToEnu`),
ENU velocities and ENU/FLU roll-pitch-yaw. Values that are not finite or not physically
plausible are rejected and counted, never stored. A vehicle whose position is older
than ``stale_after_s`` (simulated seconds) is stale and leaves the team.

``team_state`` builds the very :class:`~swarmcore.world.TeamState` the policy consumes
in training, with a batch dimension of 1.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Iterable
from dataclasses import dataclass
from typing import cast

import numpy as np
import pymap3d
import torch
from pymap3d.ellipsoid import Ellipsoid

from swarmcore.scenario import OriginConfig
from swarmcore.world import TeamState
from swarmctl.mavtypes import Attitude, GlobalPositionInt, MavMessage

__all__ = ["GeodeticToEnu", "TelemetryStats", "TelemetryStore", "rpy_enu_from_ned"]

log = logging.getLogger(__name__)

#: Plausibility limits: anything beyond is a sensor fault or a corrupted packet.
MAX_RANGE_M = 100_000.0
MAX_SPEED_M_S = 150.0
ALT_RANGE_M = (-1_000.0, 20_000.0)


class GeodeticToEnu:
    """:func:`swarmcore.frames.geodetic_to_enu` (``pymap3d.geodetic2enu``, WGS-84) for
    one origin, bit for bit: the target through pymap3d's own ``geodetic2ecef``, then
    ``uvw2enu``'s numpy expressions in its order; the origin's ECEF position and
    trigonometry, which pymap3d computes again on every call, are kept."""

    def __init__(self, origin: OriginConfig) -> None:
        self.origin = origin
        self._ell = Ellipsoid.from_name("wgs84")
        self._x0, self._y0, self._z0 = pymap3d.geodetic2ecef(
            origin.lat_deg, origin.lon_deg, origin.alt_m, self._ell
        )
        lat0, lon0 = np.radians(origin.lat_deg), np.radians(origin.lon_deg)
        self._cos_lat0, self._sin_lat0 = np.cos(lat0), np.sin(lat0)
        self._cos_lon0, self._sin_lon0 = np.cos(lon0), np.sin(lon0)

    def __call__(self, lat_deg: float, lon_deg: float, alt_m: float) -> tuple[float, float, float]:
        x1, y1, z1 = pymap3d.geodetic2ecef(lat_deg, lon_deg, alt_m, self._ell)
        u, v, w = x1 - self._x0, y1 - self._y0, z1 - self._z0
        t = self._cos_lon0 * u + self._sin_lon0 * v
        east = -self._sin_lon0 * u + self._cos_lon0 * v
        up = self._cos_lat0 * t + self._sin_lat0 * w
        north = -self._sin_lat0 * t + self._cos_lat0 * w
        return float(east), float(north), float(up)


def _wrap_pi(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


def rpy_enu_from_ned(roll: float, pitch: float, yaw: float) -> tuple[float, float, float]:
    """NED/FRD ZYX Euler angles as ENU/FLU ZYX Euler angles.

    Flipping the body y and z axes and swapping the world's x and y keeps roll, negates
    pitch and turns a clockwise-from-north heading into counter-clockwise-from-east.
    """
    return roll, -pitch, _wrap_pi(math.pi / 2 - yaw)


@dataclass
class TelemetryStats:
    positions: int = 0
    attitudes: int = 0
    rejected: int = 0

    def as_dict(self) -> dict[str, int]:
        return {"positions": self.positions, "attitudes": self.attitudes, "rejected": self.rejected}


class TelemetryStore:
    """Per-role arrays (pursuers, targets) of the latest converted telemetry."""

    def __init__(
        self,
        origin: OriginConfig,
        pursuer_ids: Iterable[int],
        target_ids: Iterable[int],
        *,
        stale_after_s: float = 1.0,
    ) -> None:
        self.origin = origin
        self._to_enu = GeodeticToEnu(origin)
        self.pursuer_ids = list(pursuer_ids)
        self.target_ids = list(target_ids)
        self.stale_after_s = stale_after_s
        self.stats = TelemetryStats()
        self._slot: dict[int, tuple[int, int]] = {}
        for i, s in enumerate(self.pursuer_ids):
            self._slot[s] = (0, i)
        for i, s in enumerate(self.target_ids):
            self._slot[s] = (1, i)
        n = (len(self.pursuer_ids), len(self.target_ids))
        self.pos_enu_m = [np.zeros((k, 3)) for k in n]
        self.vel_enu_m_s = [np.zeros((k, 3)) for k in n]
        self.rpy_enu_rad = [np.zeros((k, 3)) for k in n]
        # Simulated receive times; -inf = never.
        self.t_pos_s = [np.full(k, -math.inf) for k in n]
        self.t_att_s = [np.full(k, -math.inf) for k in n]
        self.t_hb_s = [np.full(k, -math.inf) for k in n]

    # ------------------------------------------------------------------ updates
    def on_heartbeat(self, sysid: int, now_s: float) -> None:
        slot = self._slot.get(sysid)
        if slot is not None:
            self.t_hb_s[slot[0]][slot[1]] = now_s

    def handle(self, sysid: int, msg: MavMessage, now_s: float) -> bool:
        """Store a GLOBAL_POSITION_INT or ATTITUDE; False when it was rejected."""
        slot = self._slot.get(sysid)
        if slot is None:
            return False
        mtype = msg.get_type()
        if mtype == "GLOBAL_POSITION_INT":
            return self._position(sysid, slot, cast(GlobalPositionInt, msg), now_s)
        if mtype == "ATTITUDE":
            return self._attitude(sysid, slot, cast(Attitude, msg), now_s)
        return False

    def _reject(self, sysid: int, why: str) -> bool:
        self.stats.rejected += 1
        if self.stats.rejected <= 10 or self.stats.rejected % 1000 == 0:
            log.warning(
                "vehicle %d: telemetry rejected (%s); %d rejected so far",
                sysid,
                why,
                self.stats.rejected,
            )
        return False

    def _position(
        self, sysid: int, slot: tuple[int, int], msg: GlobalPositionInt, now_s: float
    ) -> bool:
        lat_deg, lon_deg = msg.lat * 1e-7, msg.lon * 1e-7
        alt_m = msg.alt * 1e-3
        if not (-90.0 <= lat_deg <= 90.0 and -180.0 <= lon_deg <= 180.0):
            return self._reject(sysid, f"lat/lon {lat_deg}, {lon_deg} out of range")
        if msg.lat == 0 and msg.lon == 0:
            return self._reject(sysid, "no position fix (0, 0)")
        to_enu = self._to_enu
        if to_enu.origin is not self.origin:  # a store moved to another origin
            to_enu = self._to_enu = GeodeticToEnu(self.origin)
        enu = to_enu(lat_deg, lon_deg, alt_m)
        # NED cm/s -> ENU m/s.
        why = self.set_position(sysid, enu, (msg.vy * 0.01, msg.vx * 0.01, -msg.vz * 0.01), now_s)
        return True if why is None else self._reject(sysid, why)

    def set_position(
        self,
        sysid: int,
        pos_enu_m: tuple[float, float, float],
        vel_enu_m_s: tuple[float, float, float],
        t_s: float,
    ) -> str | None:
        """Store one vehicle's position and velocity, dated ``t_s``, after the
        plausibility checks; the reason when they refuse it (nothing stored, nothing
        counted: the caller reports it). Any track source (GLOBAL_POSITION_INT here,
        ADSB_VEHICLE in :mod:`swarmctl.adsb`) stores through this."""
        role, i = self._slot[sysid]
        e, n, u = pos_enu_m
        if not (math.hypot(e, n) <= MAX_RANGE_M and ALT_RANGE_M[0] <= u <= ALT_RANGE_M[1]):
            return f"position {e:.0f}, {n:.0f}, {u:.0f} m ENU is absurd"
        speed = math.sqrt(sum(v * v for v in vel_enu_m_s))
        if not speed <= MAX_SPEED_M_S:
            return f"speed {speed:.0f} m/s"
        self.pos_enu_m[role][i] = pos_enu_m
        self.vel_enu_m_s[role][i] = vel_enu_m_s
        self.t_pos_s[role][i] = t_s
        self.stats.positions += 1
        return None

    def _attitude(
        self, sysid: int, slot: tuple[int, int], msg: Attitude, now_s: float
    ) -> bool:
        r, p, y = msg.roll, msg.pitch, msg.yaw
        if not all(math.isfinite(a) and abs(a) <= 2 * math.pi for a in (r, p, y)):
            return self._reject(sysid, f"attitude {r}, {p}, {y} rad")
        role, i = slot
        self.rpy_enu_rad[role][i] = rpy_enu_from_ned(r, p, y)
        self.t_att_s[role][i] = now_s
        self.stats.attitudes += 1
        return True

    # ------------------------------------------------------------------ queries
    def fresh(self, role: int, now_s: float) -> np.ndarray:
        """Bool per vehicle of ``role`` (0 pursuers, 1 targets): a recent position."""
        return (now_s - self.t_pos_s[role]) <= self.stale_after_s

    def fresh_one(self, sysid: int, now_s: float) -> bool:
        role, i = self._slot[sysid]
        return bool(now_s - self.t_pos_s[role][i] <= self.stale_after_s)

    def has_position(self, sysid: int) -> bool:
        role, i = self._slot[sysid]
        return bool(math.isfinite(self.t_pos_s[role][i]))

    def position_age_s(self, sysid: int, now_s: float) -> float:
        role, i = self._slot[sysid]
        return float(now_s - self.t_pos_s[role][i])

    def team_state(self, p_active: np.ndarray, e_active: np.ndarray, t_s: float) -> TeamState:
        """A batch-1 TeamState; ``p_active``/``e_active`` are the caller's masks.

        The float32 copies are made by numpy (the same rounding as torch's ``.to``), then
        wrapped: one torch call per field instead of three (issue 11's tick budget)."""

        def f32(a: np.ndarray) -> torch.Tensor:
            return torch.from_numpy(a[None].astype(np.float32))

        def mask(a: np.ndarray) -> torch.Tensor:
            return torch.from_numpy(np.array(a, dtype=bool)[None])

        return TeamState(
            p_pos=f32(self.pos_enu_m[0]),
            p_vel=f32(self.vel_enu_m_s[0]),
            p_rpy=f32(self.rpy_enu_rad[0]),
            p_active=mask(p_active),
            e_pos=f32(self.pos_enu_m[1]),
            e_vel=f32(self.vel_enu_m_s[1]),
            e_active=mask(e_active),
            t_s=torch.from_numpy(np.array([t_s], dtype=np.float32)),
        )
