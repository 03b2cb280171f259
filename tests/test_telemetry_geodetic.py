"""The bridge's geodetic -> ENU (``swarmctl.telemetry.GeodeticToEnu``, the origin's part
kept) is bit for bit ``swarmcore.frames.geodetic_to_enu`` (pymap3d), for random points
around several origins, and the store converts GLOBAL_POSITION_INT with it."""

from __future__ import annotations

import math
import random

import pytest

from swarmcore.frames import geodetic_to_enu
from swarmcore.scenario import OriginConfig
from swarmctl.telemetry import GeodeticToEnu, TelemetryStore

ORIGINS = [(47.397742, 8.545594, 488.0), (0.0, 0.0, 0.0), (-33.9, 151.2, 30.0), (89.5, -179.9, 5.0)]


def _bits(v: tuple[float, ...]) -> tuple[str, ...]:
    return tuple(float(x).hex() for x in v)


@pytest.mark.parametrize("o", ORIGINS)
def test_random_points_convert_bit_for_bit(o: tuple[float, float, float]) -> None:
    origin = OriginConfig(lat_deg=o[0], lon_deg=o[1], alt_m=o[2])
    conv = GeodeticToEnu(origin)
    rng = random.Random(str(o))
    for k in range(2000):
        span = (1e-4, 0.05, 2.0)[k % 3]  # metres, kilometres, hundreds of kilometres
        lat = max(-90.0, min(90.0, o[0] + rng.uniform(-span, span)))
        lon = o[1] + rng.uniform(-span, span)
        alt = o[2] + rng.uniform(-100.0, 3000.0)
        assert _bits(conv(lat, lon, alt)) == _bits(geodetic_to_enu(lat, lon, alt, origin))


def test_the_store_converts_positions_with_it() -> None:
    origin = OriginConfig(lat_deg=47.397742, lon_deg=8.545594, alt_m=488.0)
    store = TelemetryStore(origin, [1], [101])

    class Gpi:
        lat, lon, alt = 473978000, 85457000, 600_000
        vx, vy, vz = 100, -200, 30

        def get_type(self) -> str:
            return "GLOBAL_POSITION_INT"

    assert store.handle(1, Gpi(), 1.0)  # type: ignore[arg-type]
    want = geodetic_to_enu(47.3978, 8.5457, 600.0, origin)
    assert _bits(tuple(store.pos_enu_m[0][0])) == _bits(want)
    assert not math.isinf(store.t_pos_s[0][0])
