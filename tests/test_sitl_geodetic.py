"""The mock's ENU -> geodetic conversion (``sitl_mock.mavlink.geodetic``) is bit for bit
``pymap3d.enu2geodetic``: random fleets in and far beyond an arena, column views of an
``(N, 3)`` array as the snapshot passes them, several origins, and the points pymap3d
treats apart (the polar axis, inside the earth, not finite), which it hands to pymap3d."""

from __future__ import annotations

import numpy as np
import pymap3d
import pytest

from sitl_mock.mavlink.geodetic import EnuToGeodetic

ORIGINS = [(47.397742, 8.545594, 488.0), (0.0, 0.0, 0.0), (-33.9, 151.2, 30.0), (89.9, -179.9, 5.0)]


def _same(a: tuple[np.ndarray, ...], b: tuple[np.ndarray, ...]) -> None:
    for x, y in zip(a, b, strict=True):
        x, y = np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64)
        assert x.shape == y.shape
        assert x.tobytes() == y.tobytes()  # bit for bit, NaN and -0.0 included


@pytest.mark.parametrize("origin", ORIGINS)
def test_random_fleets_convert_bit_for_bit(origin: tuple[float, float, float]) -> None:
    rng = np.random.default_rng(abs(hash(origin)) % 2**32)
    conv = EnuToGeodetic(*origin)
    for k in range(300):
        n = int(rng.integers(1, 40))
        scale = (10.0, 3_000.0, 100_000.0)[k % 3]
        pos = rng.uniform(-scale, scale, size=(n, 3))
        pos[:, 2] = np.abs(pos[:, 2]) * (0.2 if k % 2 else 1.0)
        cols = (pos[:, 0], pos[:, 1], pos[:, 2])  # strided views, as world_snapshots passes
        _same(conv(*cols), pymap3d.enu2geodetic(*cols, *origin))
        flat = tuple(np.ascontiguousarray(c) for c in cols)
        _same(conv(*flat), pymap3d.enu2geodetic(*flat, *origin))


def test_the_points_pymap3d_treats_apart_go_to_pymap3d() -> None:
    origin = ORIGINS[0]
    conv = EnuToGeodetic(*origin)
    x0, y0, z0 = pymap3d.geodetic2ecef(*origin)
    centre = pymap3d.ecef2enu(0.0, 0.0, 0.0, *origin)  # the centre of the earth
    pole = pymap3d.ecef2enu(0.0, 0.0, 6_400_000.0, *origin)  # on the polar axis
    deep = (np.array([1.0]), np.array([2.0]), np.array([-1_000_000.0]))  # inside the ellipsoid
    for special in (centre, pole):
        e, n, u = (np.array([100.0, float(c)]) for c in special)
        _same(conv(e, n, u), pymap3d.enu2geodetic(e, n, u, *origin))
    _same(conv(*deep), pymap3d.enu2geodetic(*deep, *origin))
    bad = (np.array([np.nan, 1.0]), np.array([0.0, np.inf]), np.array([5.0, 5.0]))
    with np.errstate(invalid="ignore"):
        _same(conv(*bad), pymap3d.enu2geodetic(*bad, *origin))
    assert (x0, y0, z0) == pymap3d.geodetic2ecef(*origin)
