"""ENU -> geodetic for the fleet's snapshot, as pymap3d computes it, without its checks.

``pymap3d.enu2geodetic`` on the fleet's positions was about a quarter of the mock's
snapshot after every world step (issue 11's profile): besides the arithmetic it builds
the WGS-84 ellipsoid, converts the origin to ECEF and its trigonometry again on every
call, and runs ``numpy.isclose`` three times and boolean-indexed copies of every array
for the rare points on the axis or at the centre. :class:`EnuToGeodetic` keeps what
depends on the origin only and does the rest with the very numpy expressions pymap3d
evaluates (You's closed form, ``pymap3d.ecef.ecef2geodetic``), in its order, on the same
float64 arrays, so each value is bit for bit pymap3d's; points pymap3d treats apart
(on the polar axis, at the centre of the earth, inside the ellipsoid, not finite) go
to pymap3d itself. ``tests/test_sitl_geodetic.py`` compares the two bit for bit.
"""

from __future__ import annotations

from math import pi

import numpy as np
import pymap3d
from numpy import arctan as atan
from numpy import arctan2 as atan2
from numpy import cos, degrees, finfo, hypot, radians, sin, sqrt, tan, where
from pymap3d.ellipsoid import Ellipsoid

__all__ = ["EnuToGeodetic"]

_LIM_PI2 = pi / 2 - finfo(np.float64).eps
#: ``numpy.isclose(v, 0)``: ``abs(v) <= atol`` with its default atol
_ISCLOSE_ATOL = 1e-8


class EnuToGeodetic:
    """``pymap3d.enu2geodetic(e, n, u, lat0, lon0, h0)`` (WGS-84, degrees) for one origin."""

    def __init__(self, lat0_deg: float, lon0_deg: float, h0_m: float) -> None:
        self.origin = (lat0_deg, lon0_deg, h0_m)
        ell = Ellipsoid.from_name("wgs84")
        self._a, self._b = ell.semimajor_axis, ell.semiminor_axis
        # enu2ecef: the origin in ECEF, and enu2uvw's trigonometry of it
        self._x0, self._y0, self._z0 = pymap3d.geodetic2ecef(lat0_deg, lon0_deg, h0_m, ell)
        lat0, lon0 = radians(lat0_deg), radians(lon0_deg)
        self._cos_lat0, self._sin_lat0 = cos(lat0), sin(lat0)
        self._cos_lon0, self._sin_lon0 = cos(lon0), sin(lon0)
        self._E = sqrt(self._a**2 - self._b**2)

    def __call__(
        self, east: np.ndarray, north: np.ndarray, up: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Latitude, longitude (degrees) and ellipsoid height (m) of float64 arrays."""
        # pymap3d.ecef.enu2uvw, then enu2ecef's sum
        t = self._cos_lat0 * up - self._sin_lat0 * north
        w = self._sin_lat0 * up + self._cos_lat0 * north
        u = self._cos_lon0 * t - self._sin_lon0 * east
        v = self._sin_lon0 * t + self._cos_lon0 * east
        x, y, z = self._x0 + u, self._y0 + v, self._z0 + w
        # pymap3d.ecef.ecef2geodetic, its usual branch
        a, b, E = self._a, self._b, self._E
        r = sqrt(x**2 + y**2 + z**2)
        u = sqrt(0.5 * (r**2 - E**2) + 0.5 * hypot(r**2 - E**2, 2 * E * z))
        hxy = hypot(x, y)
        inside = x**2 / a**2 + y**2 / a**2 + z**2 / b**2 < 1
        if not (
            np.isfinite(r).all()
            and (np.abs(u) > _ISCLOSE_ATOL).all()
            and (np.abs(hxy) > _ISCLOSE_ATOL).all()
            and not inside.any()
        ):
            lat0, lon0, h0 = self.origin
            return pymap3d.enu2geodetic(east, north, up, lat0, lon0, h0)
        huE = hypot(u, E)
        Beta = atan(huE / u * z / hxy)
        Beta = Beta + ((b * u - a * huE + E**2) * sin(Beta)) / (
            a * huE * 1 / cos(Beta) - E**2 * cos(Beta)
        )
        lat = atan(a / b * tan(Beta))
        lat = where(Beta >= _LIM_PI2, pi / 2, lat)
        lat = where(Beta <= -_LIM_PI2, -pi / 2, lat)
        lon = atan2(y, x)
        cosBeta = cos(Beta)
        cosBeta = where(Beta >= _LIM_PI2, 0, cosBeta)
        cosBeta = where(Beta <= -_LIM_PI2, 0, cosBeta)
        alt = hypot(z - b * sin(Beta), hxy - a * cosBeta)
        return degrees(lat), degrees(lon), alt
