"""The safety layer between the policy and the links: geofence and pursuer separation.

Applied every tick to the team's actions (physical ``(a_theta, a_psi, a_n)``, ENU), after
the policy (or its rule-based fallback) and before encoding:

- **Separation**: when two pursuers are inside a guard (``min_separation_m`` and 10 %),
  or their closest approach within ``horizon_s`` (on current velocities) would be, each
  one's commanded acceleration loses its component toward the other and gains one away
  (straight apart when already too close, else widening the miss), scaled by how much
  is needed: inside the guard by the depth (none at the guard, full at
  ``min_separation_m``), for a predicted miss by its depth into that band over what the
  band and full authority from both after ``reaction_s`` can take up, so the push is a
  continuous function of the state (it is the depth's at the closest approach itself).
  A switch at full authority chattered as teams converged on a target, and so did a
  push that widened the miss exactly to the guard (full within a tick as the time left
  ran out, nothing once the pair passed).
- **Geofence**: the scenario's arena cylinder, its wall moved in by ``fence_margin_m``,
  its floor and ceiling by ``vertical_margin_m``. Toward each of the three the approach
  speed is limited to the one from which full authority still stops the pursuer at
  the fence after ``reaction_s`` of flight at that speed (which covers the attitude lag
  and the link latency): ``v_lim = a (sqrt(t_r^2 + 2 d / a) - t_r)`` at distance
  ``d``, as ArduPilot's ``AC_Avoid`` limits the velocity toward a fence. The
  acceleration toward the fence is bounded by ``-a + FENCE_GAIN_1_S (v_lim - v)``: full
  authority back inside from ``v_lim`` on (the stopping point on the fence, where a
  switch would act), graded below it, so the correction grows with the state instead
  of switching. A switch chattered: a pursuer diving at the floor had its thrust axis
  flipped 50 degrees between the policy's dive and a vertical climb at every other tick
  for seconds (attitude error p95 26 degrees in a 3v1-fan engagement on the multirotor,
  the uncorrected steps' mean 1.9). At the wall the radial part is bounded so and the
  tangential part gives what the bound leaves of the lateral authority. The fence wins
  over separation: it acts last.

Why accelerations: an action is a thrust vector, ``g (a_n u - e_z)`` is the acceleration
it commands, so corrections add in that space and map back one-to-one onto an action
(elevation, azimuth, load factor), then onto the vehicle's bounds (tilt, n_max).
Counters say how often each correction acted; the controller exposes them in its stats.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from pydantic import BaseModel, ConfigDict, Field, StrictBool, ValidationInfo, field_validator

from swarmcore.kinematics import GRAVITY_M_S2, ActionBounds
from swarmcore.scenario import Scenario

__all__ = ["SAFETY_KEYS", "SafetyConfig", "SafetyLayer", "SafetySettingError", "SafetyStats"]


#: The numeric settings and their absolute upper bounds (the scenario's come on top, in
#: :meth:`SafetyConfig.check`): a reaction time or horizon beyond these is a typo.
_ABS_MAX = {"reaction_s": 5.0, "horizon_s": 30.0}
SAFETY_KEYS = (
    "enabled",
    "fence_margin_m",
    "vertical_margin_m",
    "min_separation_m",
    "reaction_s",
    "horizon_s",
)


class SafetySettingError(ValueError):
    """One unusable safety setting: ``key`` (the field's name), ``problem`` (why, with the
    bound). Callers rename the key to what the user typed (a flag, a config key)."""

    def __init__(self, key: str, problem: str) -> None:
        self.key = key
        self.problem = problem
        super().__init__(f"safety {key}: {problem}")


class SafetyConfig(BaseModel):
    """The safety layer's settings: one model for the layer, ``swarmctl.toml``'s
    ``[safety]``, the engagement spec and a REST start request (unknown keys refused).

    ``fence_margin_m``: how far inside the arena's wall the fence stands;
    ``vertical_margin_m``: how far above its floor and below its ceiling;
    ``min_separation_m``: the closest two pursuers may come (0: separation off);
    ``reaction_s``: the flight time before a correction bites (attitude lag, latency,
    one tick); ``horizon_s``: how far ahead near misses are predicted.
    ``enabled=False`` flies the policy's actions unchanged (counted, never corrected).
    Each value is checked on its own here, against the arena by :meth:`check`."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    enabled: StrictBool = Field(
        default=True, description="false: no geofence, no separation (warned loudly)"
    )
    fence_margin_m: float = Field(
        default=20.0, description="geofence this far inside the arena's wall, m"
    )
    # Floor and ceiling: the world already clamps every vehicle to the arena's band, and
    # evaders hug the ceiling. A fence 20 m inside it kept pursuers (plus their stopping
    # distance) out of capture range below them, and cut the rule-based pursuer's
    # 3v1-fan success from 77 % to 50 % in the batched world; 2 m costs nothing.
    vertical_margin_m: float = Field(
        default=2.0, description="and above its floor, below its ceiling, m"
    )
    # well inside capture radius x 2: teams still close in
    min_separation_m: float = Field(
        default=8.0, description="closest two pursuers may come, m (0: off)"
    )
    reaction_s: float = Field(default=0.8, description="flight before a correction bites (<= 5 s)")
    # how far ahead pursuer-pursuer closest approaches are predicted
    horizon_s: float = Field(default=2.0, description="near misses predicted this far ahead")

    @field_validator(*SAFETY_KEYS[1:], mode="before")
    @classmethod
    def _usable(cls, v: Any, info: ValidationInfo) -> float:
        try:
            return cls.check_value(str(info.field_name), v)
        except SafetySettingError as exc:
            raise ValueError(exc.problem) from None

    @staticmethod
    def check_value(name: str, v: object) -> float:
        """``v`` as a number if it is usable for ``name`` regardless of the scenario."""
        if isinstance(v, bool) or not (isinstance(v, int | float) and math.isfinite(v) and v >= 0):
            raise SafetySettingError(name, f"must be a finite number >= 0, got {v!r}")
        top = _ABS_MAX.get(name)
        if top is not None and v > top:
            raise SafetySettingError(name, f"must be at most {top:g} s, got {v:g}")
        return float(v)

    def check(self, scenario: Scenario) -> SafetyConfig:
        """``self`` if it makes sense in ``scenario``'s arena, else the first setting
        that does not, with its bound: a fence at most half the arena's radius inside
        the wall, floor and ceiling margins at most a quarter of the height band each,
        a separation at most half its radius (wider, a team cannot fit in the arena)."""
        a = scenario.arena
        bounds = (
            ("fence_margin_m", a.radius_m / 2, f"half the arena radius ({a.radius_m:g} m)"),
            (
                "vertical_margin_m",
                (a.alt_max_m - a.alt_min_m) / 4,
                f"a quarter of the arena's height band ({a.alt_min_m:g}..{a.alt_max_m:g} m)",
            ),
            ("min_separation_m", a.radius_m / 2, f"half the arena radius ({a.radius_m:g} m)"),
        )
        for name, top, what in bounds:
            v = getattr(self, name)
            if v > top:
                raise SafetySettingError(
                    name, f"must be at most {what} = {top:g} m in {scenario.name}, got {v:g}"
                )
        return self

    def as_dict(self) -> dict[str, Any]:
        return self.model_dump()


@dataclass
class SafetyStats:
    settings: dict[str, Any] = field(default_factory=dict)  # the SafetyConfig in effect
    ticks: int = 0
    geofence_corrections: int = 0  # pursuer-ticks bent back by the fence
    separation_corrections: int = 0  # pursuer-ticks pushed apart
    min_separation_seen_m: float = math.inf  # closest pair of active pursuers seen

    def as_dict(self) -> dict[str, Any]:
        return {
            "settings": dict(self.settings),
            "ticks": self.ticks,
            "geofence_corrections": self.geofence_corrections,
            "separation_corrections": self.separation_corrections,
            "min_separation_seen_m": (
                round(self.min_separation_seen_m, 2)
                if math.isfinite(self.min_separation_seen_m)
                else None
            ),
        }


#: The fence's gain [1/s] from the approach-speed margin ``v_lim - v`` to the acceleration
#: bound: the vehicle's acceleration answers within about 0.3 s (attitude loop and one
#: tick), so 2/s stays well damped; from ``v_lim`` down to ``v_lim - 2 a / gain`` the
#: bound relaxes from full authority to none (10 m/s at the floor, for a 1 g climb).
FENCE_GAIN_1_S = 2.0


def stop_speed_m_s(room_m: np.ndarray, a_m_s2: float, reaction_s: float) -> np.ndarray:
    """The approach speed from which ``reaction_s`` of flight, then braking at ``a_m_s2``,
    stops exactly after ``room_m`` (0 where there is no room): ``v^2 / 2a + v t_r = d``."""
    d = np.maximum(room_m, 0.0)
    return a_m_s2 * (np.sqrt(reaction_s * reaction_s + 2.0 * d / a_m_s2) - reaction_s)


#: From this many active pursuers on, :meth:`SafetyLayer._separate` takes the pairs'
#: distances from a broadcast; below, from every pair's indices (cached): fewer calls.
_BROADCAST_FROM = 32


def _row_dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Each row's ``np.dot(a[i], b[i])``, the same floats: ``np.vecdot`` (numpy >= 2, which
    pyproject requires) takes the same BLAS dot."""
    return np.vecdot(a, b)


class SafetyLayer:
    """Corrects a team's actions for one tick; see the module doc."""

    def __init__(
        self,
        scenario: Scenario,
        bounds: ActionBounds,
        config: SafetyConfig | None = None,
        *,
        tilt_max_rad: float | None = None,
    ) -> None:
        self.config = config or SafetyConfig()
        self.bounds = bounds
        arena = scenario.arena
        m = self.config.fence_margin_m
        vm = self.config.vertical_margin_m
        if arena.alt_max_m - arena.alt_min_m <= 2 * vm or arena.radius_m <= m:
            raise ValueError(
                f"safety fence_margin_m {m} leaves no room in the arena "
                f"(radius {arena.radius_m} m, {arena.alt_min_m}..{arena.alt_max_m} m)"
            )
        self.fence_radius_m = arena.radius_m - m
        self.floor_m = arena.alt_min_m + vm
        self.ceiling_m = arena.alt_max_m - vm
        n_max = bounds.n_max
        tilt = tilt_max_rad if tilt_max_rad is not None else math.pi / 2 - bounds.theta_min_rad
        # Level-flight lateral authority: bounded by the tilt and by n_max.
        self.a_lat_m_s2 = GRAVITY_M_S2 * min(math.sqrt(max(n_max**2 - 1.0, 0.0)), math.tan(tilt))
        self.a_up_m_s2 = GRAVITY_M_S2 * max(n_max - 1.0, 0.05)
        self.a_down_m_s2 = 0.5 * GRAVITY_M_S2  # half a g down: throttle back, never free fall
        self.stats = SafetyStats(settings=self.config.as_dict())
        self._low = np.array(bounds.low())
        self._high = np.array(bounds.high())
        self._pairs_ws: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
        self._triu: dict[int, tuple[np.ndarray, np.ndarray]] = {}

    # ------------------------------------------------------------------ public
    def apply(
        self,
        pos_enu_m: torch.Tensor,
        vel_enu_m_s: torch.Tensor,
        active: torch.Tensor,
        action: torch.Tensor,
    ) -> torch.Tensor:
        """Corrected actions ``(Np, 3)`` for the pursuers in ``active`` (others unchanged)."""
        a = action.detach().to(torch.float64).numpy()
        out = self.apply_np(
            pos_enu_m.detach().to(torch.float64).numpy(),
            vel_enu_m_s.detach().to(torch.float64).numpy(),
            active.detach().numpy(),
            a,
        )
        return action if out is a else torch.from_numpy(out).to(action.dtype)

    def apply_np(
        self, pos_enu_m: np.ndarray, vel_enu_m_s: np.ndarray, active: np.ndarray, action: np.ndarray
    ) -> np.ndarray:
        """:meth:`apply` on float64 numpy arrays (the control tick's own path); returns
        ``action`` itself when nothing needed correcting."""
        self.stats.ticks += 1
        if not self.config.enabled:
            return action
        p, v, a = pos_enu_m, vel_enu_m_s, action
        on = active.astype(bool) & np.isfinite(p).all(1) & np.isfinite(v).all(1)
        acc = self._accel(a)
        touched = np.zeros(len(a), dtype=bool)
        self._separate(p, v, on, acc, touched)
        self._fence(p, v, on, acc, touched)
        if not touched.any():
            return action
        out = a.copy()
        out[touched] = self._action(acc[touched], a[touched, 1])
        return np.clip(out, self._low, self._high)

    # ------------------------------------------------------------------ parts
    @staticmethod
    def _accel(a: np.ndarray) -> np.ndarray:
        """Commanded ENU acceleration ``g (n u - e_z)`` of each action."""
        th, psi, n = a[:, 0], a[:, 1], a[:, 2]
        c = np.cos(th)
        acc = np.empty_like(a)
        np.multiply(c, np.cos(psi), out=acc[:, 0])
        np.multiply(c, np.sin(psi), out=acc[:, 1])
        np.sin(th, out=acc[:, 2])
        acc *= GRAVITY_M_S2 * n[:, None]
        acc[:, 2] -= GRAVITY_M_S2
        return acc

    def _action(self, acc: np.ndarray, psi_keep: np.ndarray) -> np.ndarray:
        """The action of each acceleration, fitted into n_max and the tilt limit; vertical
        first (altitude is what keeps a vehicle off the ground)."""
        w = acc / GRAVITY_M_S2
        w[:, 2] += 1.0
        b = self.bounds
        wz = np.clip(w[:, 2], 1e-3, b.n_max)
        w_xy = w[:, :2]
        h = np.linalg.norm(w_xy, axis=1)
        tilt = math.pi / 2 - b.theta_min_rad
        h_cap = np.minimum(np.sqrt(np.maximum(b.n_max**2 - wz**2, 0.0)), wz * math.tan(tilt))
        scale = np.where(h > h_cap, h_cap / np.maximum(h, 1e-12), 1.0)
        w_xy = w_xy * scale[:, None]
        h = h * scale
        n = np.sqrt(h**2 + wz**2)
        theta = np.arctan2(wz, h)
        psi = np.where(h > 1e-6, np.arctan2(w_xy[:, 1], w_xy[:, 0]), psi_keep)
        return np.stack((theta, psi, n), -1)

    def _pair_workspace(self, m: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Two ``(m, m)`` float buffers and a boolean one for :meth:`_separate`, kept while
        the number of active pursuers stays ``m`` (no 300 KB allocations a tick at 200)."""
        ws = self._pairs_ws
        if ws is None or ws[0].shape[0] != m:
            ws = (np.empty((m, m)), np.empty((m, m)), np.empty((m, m), dtype=bool))
            self._pairs_ws = ws
        return ws

    def _all_pairs(self, m: int) -> tuple[np.ndarray, np.ndarray]:
        """Every pair of ``m`` pursuers, ``np.triu_indices`` order, kept per fleet size."""
        pairs = self._triu.get(m)
        if pairs is None:
            pairs = self._triu[m] = np.triu_indices(m, 1)
        return pairs

    def _near_pairs(
        self, pi: np.ndarray, speed: np.ndarray, guard: float | None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The closest pair into the stats, and ``(first, second, r, d)`` for a superset of
        the pairs that can come within ``guard`` in the horizon (none if ``None``), in
        ``np.triu_indices`` order, ``r``, ``d`` by the per-pair formula."""
        m = len(pi)
        # Every pair's squared distance at once: one broadcast per axis into reused
        # buffers, not 19,900 fancy-indexed pair differences at 200 pursuers. The sum
        # runs x, y, z in order, as ``(r * r).sum(-1)`` does: the same floats bit for bit.
        d2, tmp, mask = self._pair_workspace(m)
        for k in range(3):
            c = pi[:, k]
            out = d2 if k == 0 else tmp
            np.subtract(c[:, None], c[None, :], out=out)
            np.multiply(out, out, out=out)
            if k:
                np.add(d2, tmp, out=d2)
        np.fill_diagonal(d2, np.inf)  # d2 is symmetric: its minimum is the closest pair's
        st = self.stats
        st.min_separation_seen_m = min(st.min_separation_seen_m, math.sqrt(float(d2.min())))
        if guard is None:
            none = np.zeros(0, dtype=np.intp)
            return none, none, np.zeros((0, 3)), np.zeros(0)
        # Only pairs that can come within the guard in the horizon (closing at most at the
        # sum of their speeds) need the closest approach: at 200 pursuers a few hundred of
        # the 19,900. A row's reach (its own speed plus the fastest one's, a relative 1e-9
        # over) is a cheap superset; the caller's exact cut decides on what it lets
        # through, in the order (row-major upper triangle) of ``np.triu_indices``.
        reach = (guard + (speed + speed.max()) * self.config.horizon_s) * (1.0 + 1e-9)
        reach = reach * reach * (1.0 + 1e-9)
        reach[np.isnan(reach)] = np.inf  # an overflowing reach: every pair of the row
        np.less(d2, reach[:, None], out=mask)
        first, second = np.nonzero(mask)
        upper = first < second
        first, second = first[upper], second[upper]
        r = pi[first] - pi[second]
        return first, second, r, np.sqrt((r * r).sum(axis=-1))

    def _separate(
        self, p: np.ndarray, v: np.ndarray, on: np.ndarray, acc: np.ndarray, touched: np.ndarray
    ) -> None:
        d_min = self.config.min_separation_m
        idx = np.flatnonzero(on)
        m = len(idx)
        if m < 2:
            return
        st = self.stats
        pi, vi = p[idx], v[idx]
        guard = 1.1 * d_min  # a 10 % buffer: the noise on a vehicle is not predicted
        h = self.config.horizon_s
        speed = np.sqrt((vi * vi).sum(axis=-1))
        if m < _BROADCAST_FROM:  # every pair, the indices kept per fleet size
            first, second = self._all_pairs(m)
            r = pi[first] - pi[second]
            d = np.sqrt((r * r).sum(axis=-1))
            st.min_separation_seen_m = min(st.min_separation_seen_m, float(d.min()))
        else:  # the closest pair, and a superset of those within reach of the guard
            first, second, r, d = self._near_pairs(pi, speed, guard if d_min > 0 else None)
        if d_min <= 0:
            return
        maybe = d - (speed[first] + speed[second]) * h < guard
        if not maybe.any():
            return
        first, second, r, d = first[maybe], second[maybe], r[maybe], d[maybe]
        near, c = self._pair_push(r, d, vi[first] - vi[second], guard, d_min)
        push = np.zeros_like(acc)
        np.add.at(push, idx[first[near]], c[near])
        np.add.at(push, idx[second[near]], -c[near])
        pushed = idx[np.linalg.norm(push[idx], axis=-1) >= 1e-9]
        if len(pushed) == 0:
            return
        # Each pushed pursuer at once: _row_dot is the dot (BLAS) a row's own np.dot and
        # np.linalg.norm take, so the result is the per-pursuer loop's bit for bit
        # (tests/test_safety_vectorised.py holds that loop and checks it).
        pv = push[pushed]
        size = np.sqrt(_row_dot(pv, pv))
        away = pv / size[:, None]
        share = np.minimum(size, 1.0)  # of full authority
        a_i = acc[pushed]
        toward = _row_dot(a_i, away)
        closing = np.where(toward > 0.0, 0.0, toward)  # min(toward, 0.0), -0.0 and all
        # Drop the part of the command that closes in, add authority away: both as needed.
        acc[pushed] = a_i + (share * (self.a_lat_m_s2 - closing))[:, None] * away
        touched[pushed] = True
        st.separation_corrections += len(pushed)

    def _pair_push(
        self, r: np.ndarray, d: np.ndarray, w: np.ndarray, guard: float, d_min: float
    ) -> tuple[np.ndarray, np.ndarray]:
        """Per pair (``r`` first minus second, ``d`` its norm, ``w`` the relative
        velocity): which pairs push, and the first one's push, a direction scaled by the
        share of full authority needed (the second gets its negative)."""
        h, t_r = self.config.horizon_s, self.config.reaction_s
        up = np.array([0.0, 0.0, 1.0])
        away_now = np.where(d[:, None] > 1e-6, r / np.maximum(d, 1e-12)[:, None], up)
        # Closest approach within the horizon on the current velocities: only a real near
        # miss acts. Two pursuers converging on one evader from opposite sides is the
        # team's job; their paths crossing is not (a closing-speed rule fired on the
        # former and cut the rule-based pursuer's captures from 88 % to 10 %).
        ww = (w * w).sum(axis=-1)
        t_star = np.clip(-(r * w).sum(axis=-1) / np.maximum(ww, 1e-9), 0.0, h)
        miss = r + w * t_star[:, None]
        d_star = np.linalg.norm(miss, axis=-1)
        side = np.cross(w, up)  # dead head-on: sideways, opposite for the two
        n_side = np.linalg.norm(side, axis=-1)
        sideways = np.where(n_side[:, None] > 1e-9, side / np.maximum(n_side, 1e-12)[:, None], up)
        widen = np.where(
            d_star[:, None] > 1e-3, miss / np.maximum(d_star, 1e-12)[:, None], sideways
        )
        # Inside the guard: none at its edge, full at min_separation_m.
        band = guard - d_min
        s_now = np.clip((guard - d) / band, 0.0, 1.0)
        # A predicted miss: graded by how far it falls into the band, over what the band
        # and full authority from both (a (t - t_r)^2 of widening after the reaction
        # time) can take up. Continuous in the state: at the closest approach itself
        # (t* = 0, d* = d) it is s_now, and with no time left to widen it is the miss's
        # own depth. The share that widened the miss exactly to the guard, e/(a (t-t_r)^2),
        # went from 0 to full within a tick at t* = t_r and back to 0 at t* = 0: a
        # pursuer's thrust axis turned 40 degrees and back as it passed a teammate.
        left = np.maximum(t_star - t_r, 0.0)
        s_pred = np.clip((guard - d_star) / (band + self.a_lat_m_s2 * left * left), 0.0, 1.0)
        extra = np.maximum(s_pred - s_now, 0.0)  # the depth already pushes straight apart
        near = (s_now > 0.0) | (extra > 0.0)
        return near, s_now[:, None] * away_now + extra[:, None] * widen

    def _fence(
        self, p: np.ndarray, v: np.ndarray, on: np.ndarray, acc: np.ndarray, touched: np.ndarray
    ) -> None:
        # Every pursuer at once (numpy): a Python loop cost 200 pursuers milliseconds a tick.
        idx = np.flatnonzero(on)
        if len(idx) == 0:
            return
        t_r, k = self.config.reaction_s, FENCE_GAIN_1_S
        a_lat, a_up, a_down = self.a_lat_m_s2, self.a_up_m_s2, self.a_down_m_s2
        pi, vi, ai = p[idx], v[idx], acc[idx]
        r = np.hypot(pi[:, 0], pi[:, 1])
        e_r = np.where((r > 1e-6)[:, None], pi[:, :2] / np.maximum(r, 1e-12)[:, None], 0.0)
        # The bound on the acceleration toward each fence (see the module doc).
        wall = -a_lat + k * (
            stop_speed_m_s(self.fence_radius_m - r, a_lat, t_r) - (vi[:, :2] * e_r).sum(1)
        )
        floor = -a_up + k * (stop_speed_m_s(pi[:, 2] - self.floor_m, a_up, t_r) + vi[:, 2])
        ceiling = -a_down + k * (stop_speed_m_s(self.ceiling_m - pi[:, 2], a_down, t_r) - vi[:, 2])
        a_r = (ai[:, :2] * e_r).sum(1)
        out = a_r > wall
        low = -ai[:, 2] > floor
        high = ~low & (ai[:, 2] > ceiling)
        bent = out | low | high
        if not bent.any():  # the usual tick: nobody near a wall
            return
        if out.any():
            # The radial part at its bound (at most full authority inward), the tangential
            # part within what that leaves of the lateral authority.
            a_h, e = ai[out, :2], e_r[out]
            rad = np.maximum(wall[out], -a_lat)
            tan = a_h - (a_h * e).sum(1)[:, None] * e
            t_norm = np.sqrt((tan * tan).sum(1))
            t_cap = np.sqrt(np.maximum(a_lat * a_lat - rad * rad, 0.0))
            tan *= (np.minimum(t_norm, t_cap) / np.maximum(t_norm, 1e-12))[:, None]
            acc[idx[out], :2] = rad[:, None] * e + tan
        acc[idx[low], 2] = np.minimum(-floor[low], a_up)
        acc[idx[high], 2] = np.maximum(ceiling[high], -a_down)
        touched[idx[bent]] = True
        self.stats.geofence_corrections += int(bent.sum())
