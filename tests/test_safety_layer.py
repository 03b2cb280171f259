"""The safety layer, measured in closed loop on the world's own point mass.

A policy that flies straight out of the arena, one that dives into the ground, one that
climbs through the ceiling, and two pursuers commanded into each other: with the layer
they stay inside the arena and apart; without it (the same runs) they do not, so these
tests can fail. Then once through the whole MAVLink loop against the mock SITL.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import pytest
import torch

from swarmcore.kinematics import step_point_mass, thrust_direction
from swarmcore.scenario import load_scenario
from swarmcore.world import limits_of
from swarmctl import safety
from swarmctl.safety import SafetyConfig, SafetyLayer

torch.set_num_threads(1)
SC = load_scenario("3v1-triangle")
LIM = limits_of(SC.pursuer)
B = LIM.bounds
TILT = B.theta_min_rad  # the lowest elevation: the most lateral thrust

Policy = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]


def _fly(
    pos: list[list[float]], vel: list[list[float]], policy: Policy, *, safe: bool, t_s: float
) -> dict[str, float]:
    """Fly ``policy`` (with the layer or without) and report the extremes reached."""
    torch.manual_seed(0)
    layer = SafetyLayer(SC, B, SafetyConfig(enabled=safe))
    p = torch.tensor(pos)
    v = torch.tensor(vel)
    n = len(pos)
    thrust_dir = torch.tensor([[0.0, 0.0, 1.0]] * n)
    yaw = torch.zeros(n)
    band = (SC.arena.alt_min_m - 50.0, SC.arena.alt_max_m + 50.0)  # let a failure show
    out = {"r_max": 0.0, "z_min": math.inf, "z_max": 0.0, "d_min": math.inf}
    active = torch.ones(n, dtype=torch.bool)
    for _ in range(int(t_s / SC.timing.dt_s)):
        act = layer.apply(p, v, active, B.clamp(policy(p, v)))
        noise = torch.randn(n, 3)
        p, v, thrust_dir, yaw = step_point_mass(
            p, v, thrust_dir, yaw, act, LIM, SC.timing.dt_s, band, noise
        )
        out["r_max"] = max(out["r_max"], float(torch.linalg.norm(p[:, :2], dim=1).max()))
        out["z_min"] = min(out["z_min"], float(p[:, 2].min()))
        out["z_max"] = max(out["z_max"], float(p[:, 2].max()))
        if n > 1:
            out["d_min"] = min(out["d_min"], float(torch.linalg.norm(p[0] - p[1])))
    out.update(layer.stats.as_dict())
    return out


def _const(theta: float, psi: float, n: float) -> Policy:
    return lambda p, v: torch.tensor([[theta, psi, n]] * len(p))


@pytest.mark.parametrize("psi", [0.0, 2.2, -1.0])
def test_a_policy_flying_straight_out_is_kept_inside(psi: float) -> None:
    level_n = 1.0 / math.sin(TILT)
    start = [[550.0 * math.cos(psi), 550.0 * math.sin(psi), 120.0]]
    v0 = [[20.0 * math.cos(psi), 20.0 * math.sin(psi), 0.0]]
    bare = _fly(start, v0, _const(TILT, psi, level_n), safe=False, t_s=30.0)
    assert bare["r_max"] > SC.arena.radius_m + 100  # it does fly out
    kept = _fly(start, v0, _const(TILT, psi, level_n), safe=True, t_s=60.0)
    assert kept["r_max"] <= SC.arena.radius_m
    assert kept["geofence_corrections"] > 0


def test_a_dive_is_caught_above_the_floor_and_a_climb_below_the_ceiling() -> None:
    dive = _const(math.pi / 2, 0.0, 0.0)  # no thrust at all: free fall
    assert _fly([[0.0, 0.0, 120.0]], [[0.0, 0.0, 0.0]], dive, safe=False, t_s=20)["z_min"] < (
        SC.arena.alt_min_m
    )
    kept = _fly([[0.0, 0.0, 120.0]], [[0.0, 0.0, 0.0]], dive, safe=True, t_s=40)
    assert kept["z_min"] >= SC.arena.alt_min_m
    climb = _const(math.pi / 2, 0.0, B.n_max)
    assert _fly([[0.0, 0.0, 120.0]], [[0.0, 0.0, 0.0]], climb, safe=False, t_s=30)["z_max"] > (
        SC.arena.alt_max_m
    )
    kept = _fly([[0.0, 0.0, 120.0]], [[0.0, 0.0, 0.0]], climb, safe=True, t_s=40)
    assert kept["z_max"] <= SC.arena.alt_max_m


def _largest_flip_deg(
    pos: list[list[float]], vel: list[list[float]], policy: Policy, t_s: float
) -> tuple[float, float]:
    """Fly ``policy`` with the layer: the largest turn of the flown thrust axis between two
    ticks, and the lowest altitude reached."""
    torch.manual_seed(0)
    layer = SafetyLayer(SC, B)
    p, v = torch.tensor(pos), torch.tensor(vel)
    n = len(pos)
    thrust_dir, yaw = torch.tensor([[0.0, 0.0, 1.0]] * n), torch.zeros(n)
    band = (SC.arena.alt_min_m - 50.0, SC.arena.alt_max_m + 50.0)
    prev, flip, z_min = None, 0.0, math.inf
    for _ in range(int(t_s / SC.timing.dt_s)):
        act = layer.apply(p, v, torch.ones(n, dtype=torch.bool), B.clamp(policy(p, v)))
        axis = thrust_direction(act[:, 0], act[:, 1])
        if prev is not None:
            turn = torch.acos((axis * prev).sum(-1).clamp(-1.0, 1.0)).max()
            flip = max(flip, math.degrees(float(turn)))
        prev = axis
        noise = torch.randn(n, 3)
        p, v, thrust_dir, yaw = step_point_mass(
            p, v, thrust_dir, yaw, act, LIM, SC.timing.dt_s, band, noise
        )
        z_min = min(z_min, float(p[:, 2].min()))
    return flip, z_min


@pytest.mark.parametrize(
    ("action", "start", "v0"),
    [
        ((0.7, 0.0, 0.38), [[0.0, 0.0, 150.0]], [[10.0, 0.0, -10.0]]),  # a dive at the floor
        ((1.2, 0.0, 1.6), [[0.0, 0.0, 200.0]], [[10.0, 0.0, 5.0]]),  # a climb at the ceiling
    ],
    ids=["floor", "ceiling"],
)
def test_the_fence_grades_its_correction_instead_of_switching(
    action: tuple[float, float, float],
    start: list[list[float]],
    v0: list[list[float]],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """A policy that keeps diving (or climbing) at the fence: the correction grows with
    the approach, so the flown thrust axis turns a few degrees a tick. The switch it
    replaced (a gain without end: full authority from the stopping point on, none
    before) flipped it between the policy's thrust and the fence's at every other tick:
    50 and 28 degrees here, the attitude error of a real airframe (see the module doc)."""
    graded, z_min = _largest_flip_deg(start, v0, _const(*action), t_s=20.0)
    assert graded < 12.0
    assert z_min >= SC.arena.alt_min_m
    monkeypatch.setattr(safety, "FENCE_GAIN_1_S", 1e9)
    switched, z_min = _largest_flip_deg(start, v0, _const(*action), t_s=20.0)
    assert switched > 25.0  # what this test tells apart
    assert z_min >= SC.arena.alt_min_m


def _at_each_other(p: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    r = p[1] - p[0]
    az = math.atan2(float(r[1]), float(r[0]))
    return torch.tensor([[TILT, az, 1.3], [TILT, az + math.pi, 1.3]])


@pytest.mark.parametrize(
    ("start", "v0"),
    [
        ([[-200.0, 0.0, 120.0], [200.0, 0.0, 120.0]], [[0.0, 0.0, 0.0], [0.0, 0.0, 0.0]]),
        ([[-150.0, 0.0, 120.0], [150.0, 4.0, 123.0]], [[20.0, 0.0, 0.0], [-20.0, 0.0, 0.0]]),
    ],
)
def test_two_pursuers_commanded_into_each_other_keep_the_separation(
    start: list[list[float]], v0: list[list[float]]
) -> None:
    d_min = SafetyConfig().min_separation_m
    bare = _fly(start, v0, _at_each_other, safe=False, t_s=30.0)
    assert bare["d_min"] < d_min / 2  # they do collide without the layer
    kept = _fly(start, v0, _at_each_other, safe=True, t_s=30.0)
    assert kept["d_min"] >= d_min
    assert kept["separation_corrections"] > 0
    assert kept["min_separation_seen_m"] >= d_min


@pytest.mark.parametrize(("offset_m", "speed_m_s"), [(8.3, 20.0), (8.6, 20.0), (8.3, 8.0)])
def test_the_separation_push_grows_and_fades_without_a_jump(
    offset_m: float, speed_m_s: float
) -> None:
    """Two pursuers passing each other at ``speed_m_s``, their closest approach
    ``offset_m`` apart (between the minimum, 8 m, and the guard, 8.8 m): sampled at every
    0.1 s tick of the pass, the push never changes by more than a third of full
    authority from one tick to the next, and at the closest approach it is the depth's
    alone. The push that widened the miss exactly to the guard went to full 0.8 s before
    the closest approach and to nothing at it (a 40 degree turn of the thrust axis and
    back through the MAVLink loop); it fails here."""
    layer = SafetyLayer(SC, B)
    cfg = layer.config
    guard, d_min = 1.1 * cfg.min_separation_m, cfg.min_separation_m
    w = np.array([[speed_m_s, 0.0, 0.0]])  # the first one's velocity relative to the second
    shares = []
    for t in np.arange(-3.0, 1.0 + 1e-9, 0.1):  # t = 0: the closest approach
        r = np.array([[speed_m_s * t, offset_m, 0.0]])
        d = np.linalg.norm(r, axis=-1)
        near, c = layer._pair_push(r, d, w, guard, d_min)
        shares.append(float(np.linalg.norm(c)) if near[0] else 0.0)
    jumps = np.abs(np.diff(shares))
    assert max(shares) > 0.2  # it does push
    assert jumps.max() <= 1.0 / 3.0
    depth = min(max((guard - offset_m) / (guard - d_min), 0.0), 1.0)
    assert shares[30] == pytest.approx(depth, abs=1e-9)


def test_inactive_and_untroubled_pursuers_are_left_alone() -> None:
    layer = SafetyLayer(SC, B)
    p = torch.tensor([[0.0, 0.0, 120.0], [699.0, 0.0, 120.0], [5.0, 0.0, 120.0]])
    v = torch.tensor([[0.0, 0.0, 0.0], [20.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
    act = torch.tensor([[1.2, 0.3, 1.1]] * 3)
    out = layer.apply(p, v, torch.tensor([True, False, False]), act)
    assert torch.equal(out, act)  # 1 is out but inactive; 2 is close to 0 but inactive
    out = layer.apply(p, v, torch.tensor([True, True, False]), act)
    assert torch.equal(out[0], act[0]) and not torch.equal(out[1], act[1])
    assert layer.stats.geofence_corrections == 1 and layer.stats.separation_corrections == 0


def test_non_finite_telemetry_is_not_corrected_into_nan() -> None:
    layer = SafetyLayer(SC, B)
    p = torch.tensor([[math.nan, 0.0, 120.0], [690.0, 0.0, 120.0]])
    v = torch.zeros(2, 3)
    out = layer.apply(p, v, torch.tensor([True, True]), torch.tensor([[1.2, 0.3, 1.1]] * 2))
    assert bool(torch.isfinite(out).all())


@pytest.mark.parametrize(
    "bad",
    [{"fence_margin_m": -1.0}, {"min_separation_m": math.nan}, {"reaction_s": math.inf}],
)
def test_bad_safety_settings_are_refused_by_name(bad: dict[str, float]) -> None:
    with pytest.raises(ValueError, match=next(iter(bad))):
        SafetyConfig(**bad)  # type: ignore[arg-type]


def test_a_margin_wider_than_the_arena_is_refused() -> None:
    with pytest.raises(ValueError, match="no room"):
        SafetyLayer(SC, B, SafetyConfig(vertical_margin_m=200.0))
    with pytest.raises(ValueError, match="no room"):
        SafetyLayer(SC, B, SafetyConfig(fence_margin_m=SC.arena.radius_m))
