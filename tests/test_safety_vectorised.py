"""The vectorised pair separation gives the per-pair formula's answer, bit for bit.

``_Reference`` is the safety layer with the separation as it was before the broadcast
(every pair from ``np.triu_indices``, a Python loop over the pushed pursuers; each
pair's push from the layer's own ``_pair_push``); the product's layer must return the
same bytes and count the same corrections on random fleets of 1 to 200 pursuers,
packed (pairs inside the guard, coincident, head-on, side by side at one velocity) and
spread (pairs outside it), at the fence, with inactive and non-finite pursuers, over
several ticks of one layer (the closest pair seen carries over, the pair buffers follow
the active count).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from swarmcore.scenario import load_scenario
from swarmcore.world import limits_of
from swarmctl.safety import SafetyConfig, SafetyLayer

SC = load_scenario("5v2")
B = limits_of(SC.pursuer).bounds


class _Reference(SafetyLayer):
    """The layer with the old separation (the per-pair formula, kept here only)."""

    def _separate(
        self, p: np.ndarray, v: np.ndarray, on: np.ndarray, acc: np.ndarray, touched: np.ndarray
    ) -> None:
        d_min = self.config.min_separation_m
        idx = np.flatnonzero(on)
        if len(idx) < 2:
            return
        st = self.stats
        pi, vi = p[idx], v[idx]
        first, second = np.triu_indices(len(idx), 1)
        r = pi[first] - pi[second]
        d = np.sqrt((r * r).sum(axis=-1))
        st.min_separation_seen_m = min(st.min_separation_seen_m, float(d.min()))
        if d_min <= 0:
            return
        guard = 1.1 * d_min
        speed = np.sqrt((vi * vi).sum(axis=-1))
        maybe = d - (speed[first] + speed[second]) * self.config.horizon_s < guard
        if not maybe.any():
            return
        first, second, r, d = first[maybe], second[maybe], r[maybe], d[maybe]
        near, c = self._pair_push(r, d, vi[first] - vi[second], guard, d_min)
        push = np.zeros_like(acc)
        np.add.at(push, idx[first[near]], c[near])
        np.add.at(push, idx[second[near]], -c[near])
        for i in idx[np.linalg.norm(push[idx], axis=-1) >= 1e-9]:
            size = float(np.linalg.norm(push[i]))
            away = push[i] / size
            toward = float(np.dot(acc[i], away))
            acc[i] = acc[i] + (min(size, 1.0) * (self.a_lat_m_s2 - min(toward, 0.0))) * away
            touched[i] = True
            st.separation_corrections += 1


def _fleet(
    rng: np.random.Generator, n: int, spread_m: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Positions in a box ``spread_m`` wide (some at the fence), velocities, an active
    mask with a few pursuers off or non-finite, and actions across the bounds."""
    fence = SC.arena.radius_m - 20.0
    p = rng.uniform((-spread_m, -spread_m, 60.0), (spread_m, spread_m, 240.0), (n, 3))
    v = rng.uniform(-15.0, 15.0, (n, 3))
    kind = rng.integers(0, 12, n)
    az = rng.uniform(-math.pi, math.pi, n)
    wall = kind == 0  # on the fence, flying out
    p[wall, 0], p[wall, 1] = fence * np.cos(az[wall]), fence * np.sin(az[wall])
    v[wall, :2] = 12.0 * np.stack((np.cos(az[wall]), np.sin(az[wall])), -1)
    p[kind == 1, 2] = SC.arena.alt_min_m + 2.0  # on the floor, diving
    v[kind == 1, 2] = -5.0
    p[kind == 2, 2] = SC.arena.alt_max_m - 2.0  # under the ceiling, climbing
    v[kind == 2, 2] = 5.0
    if n >= 2:  # a coincident pair, a pair side by side at one velocity, a head-on pair
        j = rng.integers(0, n, 6)
        p[j[1]] = p[j[0]]
        p[j[3]], v[j[3]] = p[j[2]] + (3.0, 0.0, 0.0), v[j[2]]
        p[j[5]] = p[j[4]] + (30.0, 0.0, 0.0)
        v[j[4]], v[j[5]] = (10.0, 0.0, 0.0), (-10.0, 0.0, 0.0)
    a = rng.uniform(B.low(), B.high(), (n, 3))
    active = rng.random(n) > 0.1
    p[kind == 3] = np.nan  # lost telemetry: off the pairs and the fence
    v[kind == 4, 1] = np.inf
    return p, v, active, a


def _same(x: np.ndarray, y: np.ndarray) -> bool:
    return x.dtype == y.dtype and x.shape == y.shape and x.tobytes() == y.tobytes()


CONFIGS = [
    SafetyConfig(),
    SafetyConfig(min_separation_m=15.0, horizon_s=5.0, reaction_s=0.3),
    SafetyConfig(min_separation_m=8.0, horizon_s=0.0),
    SafetyConfig(min_separation_m=0.0),  # separation off: the closest pair is still seen
]


@pytest.mark.parametrize("n", [1, 2, 5, 50, 200])
@pytest.mark.parametrize("config", CONFIGS, ids=["default", "wide", "no-horizon", "off"])
def test_the_vectorised_separation_gives_the_per_pair_answer_bit_for_bit(
    n: int, config: SafetyConfig
) -> None:
    rng = np.random.default_rng(n)
    new, ref = SafetyLayer(SC, B, config), _Reference(SC, B, config)
    for tick in range(40):
        spread = (3.0, 15.0, 60.0, 250.0, 700.0)[tick % 5]
        p, v, active, a = _fleet(rng, n, spread)
        got = new.apply_np(p, v, active, a)
        want = ref.apply_np(p, v, active, a)
        assert _same(got, want), (tick, spread, np.abs(got - want).max())
        assert (got is a) == (want is a)  # untouched: the very same array back
        assert new.stats.as_dict() == ref.stats.as_dict()
        assert new.stats.min_separation_seen_m == ref.stats.min_separation_seen_m
    if n >= 50 and config.min_separation_m > 0:  # the cases above did reach the corrections
        assert new.stats.separation_corrections > 0
        assert new.stats.geofence_corrections > 0


def test_pairs_at_the_guard_and_across_fleet_sizes_in_one_layer() -> None:
    """Pairs placed a hair inside and outside the guard (and its predicted reach), with the
    active count changing tick to tick (the buffers follow it), through ``apply``."""
    rng = np.random.default_rng(7)
    new, ref = SafetyLayer(SC, B), _Reference(SC, B)
    guard = 1.1 * new.config.min_separation_m
    h = new.config.horizon_s
    touched = 0
    for tick in range(60):
        n = int(rng.integers(2, 40))
        p = rng.uniform((-300.0, -300.0, 80.0), (300.0, 300.0, 200.0), (n, 3))
        v = rng.uniform(-8.0, 8.0, (n, 3))
        v[0] = 0.0
        s1 = float(np.sqrt((v[1] * v[1]).sum()))
        # pair 0-1 right at its predicted reach: d - s1 * h against the guard
        d = float(np.nextafter(guard + s1 * h, (-1.0) ** tick * math.inf))
        p[1] = p[0] + (d, 0.0, 0.0)
        if n > 3:  # pair 2-3 still, right at the guard itself
            v[2] = v[3] = 0.0
            p[3] = p[2] + (0.0, float(np.nextafter(guard, (-1.0) ** tick * math.inf)), 0.0)
        a = rng.uniform(B.low(), B.high(), (n, 3))
        active = rng.random(n) > 0.2
        args = (torch.from_numpy(p), torch.from_numpy(v), torch.from_numpy(active))
        got = new.apply(*args, torch.from_numpy(a)).numpy()
        want = ref.apply(*args, torch.from_numpy(a)).numpy()
        assert _same(got, want), tick
        assert new.stats.as_dict() == ref.stats.as_dict()
        touched += int((got != a).any())
    assert touched > 0
    assert new.stats.separation_corrections > 0


def test_a_disabled_layer_and_no_active_pursuer_pass_the_actions_through() -> None:
    rng = np.random.default_rng(3)
    p, v, _, a = _fleet(rng, 50, 3.0)
    off = SafetyLayer(SC, B, SafetyConfig(enabled=False))
    assert off.apply_np(p, v, np.ones(50, bool), a) is a
    layer = SafetyLayer(SC, B)
    assert layer.apply_np(p, v, np.zeros(50, bool), a) is a
    assert layer.stats.min_separation_seen_m == math.inf
