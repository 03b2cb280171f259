"""The batched world: determinism, isolation, physics directions, capture and escape rules."""

from __future__ import annotations

import math

import pytest
import torch

from policy.heuristic import HeuristicPursuer
from swarmcore import BatchedWorld, Outcome, load_scenario
from swarmcore.kinematics import GRAVITY_M_S2, VehicleLimits, step_point_mass, velocity_to_action

BUILTINS = ["3v1-fan", "3v1-triangle", "5v2"]


def _hover(world: BatchedWorld) -> torch.Tensor:
    act = torch.zeros(world.batch, world.scenario.n_pursuers, 3)
    act[..., 0] = math.pi / 2
    act[..., 2] = 1.0
    return act


@pytest.mark.parametrize("name", BUILTINS)
def test_same_seed_same_episodes_and_isolated_from_global_rng(name: str) -> None:
    sc = load_scenario(name)
    runs = []
    for disturb in (False, True):
        torch.manual_seed(123)
        world = BatchedWorld(sc, 16, seed=5)
        pol = HeuristicPursuer(sc)
        for _ in range(50):
            if disturb:
                torch.rand(100)  # the caller's RNG must not leak into the world
            world.step(pol.act(world.team_state()))
        runs.append((world.p_pos.clone(), world.e_pos.clone()))
    assert torch.equal(runs[0][0], runs[1][0]) and torch.equal(runs[0][1], runs[1][1])
    other = BatchedWorld(sc, 16, seed=6)
    assert not torch.equal(other.p_pos, BatchedWorld(sc, 16, seed=5).p_pos)


@pytest.mark.parametrize("name", BUILTINS)
def test_deployment_inside_arena_and_band(name: str) -> None:
    sc = load_scenario(name)
    world = BatchedWorld(sc, 256, seed=1)
    assert world.p_pos.shape == (256, sc.n_pursuers, 3)
    assert world.e_pos.shape == (256, sc.n_evaders, 3)
    for pos in (world.p_pos, world.e_pos):
        assert bool((pos[..., :2].norm(dim=-1) < sc.arena.radius_m).all())
        assert bool((pos[..., 2] >= sc.arena.alt_min_m).all())
        assert bool((pos[..., 2] <= sc.arena.alt_max_m).all())


def test_hover_action_holds_altitude() -> None:
    limits = VehicleLimits(20.0, 2.0, math.radians(50), 0.2, 0.0)
    pos = torch.tensor([[[0.0, 0.0, 100.0]]])
    vel = torch.zeros(1, 1, 3)
    up = torch.tensor([[[0.0, 0.0, 1.0]]])
    act = torch.tensor([[[math.pi / 2, 0.0, 1.0]]])
    for _ in range(100):
        pos, vel, up, _ = step_point_mass(
            pos, vel, up, torch.zeros(1, 1), act, limits, 0.1, (0, 500), None
        )
    assert torch.allclose(pos, torch.tensor([[[0.0, 0.0, 100.0]]]), atol=1e-3)


def test_tilted_thrust_accelerates_along_its_azimuth_and_speed_is_limited() -> None:
    limits = VehicleLimits(20.0, 2.0, math.radians(50), 0.2, 0.0)
    psi = math.radians(90)  # north
    act = velocity_to_action(torch.zeros(1, 1, 3), torch.tensor([[[0.0, 20.0, 0.0]]]), 1.5, limits)
    assert act[0, 0, 1].item() == pytest.approx(psi, abs=1e-5)
    assert act[0, 0, 0].item() >= math.pi / 2 - math.radians(50) - 1e-6
    pos, vel = torch.tensor([[[0.0, 0.0, 100.0]]]), torch.zeros(1, 1, 3)
    up = torch.tensor([[[0.0, 0.0, 1.0]]])
    yaw = torch.zeros(1, 1)
    for _ in range(300):
        act = velocity_to_action(vel, torch.tensor([[[0.0, 20.0, 0.0]]]), 1.5, limits)
        pos, vel, up, yaw = step_point_mass(pos, vel, up, yaw, act, limits, 0.1, (0, 500), None)
    assert vel.norm().item() <= 20.0 + 1e-4
    assert vel[0, 0, 1].item() > 19.0 and abs(vel[0, 0, 0].item()) < 0.5
    assert abs(pos[0, 0, 2].item() - 100.0) < 10.0  # the attitude lag costs a little height


def test_vertical_priority_keeps_the_demanded_climb_when_the_tilt_limit_clamps() -> None:
    """Beyond the tilt limit the pursuers' loop (``vertical_priority``) gives up horizontal
    thrust, never height: a hard horizontal demand holds altitude and a steep descent
    demand cuts thrust, where the frozen evaders' loop keeps the norm and climbs."""
    limits = VehicleLimits(20.0, 2.0, math.radians(50), 0.2, 0.0)
    theta_min = math.pi / 2 - math.radians(50)
    still = torch.zeros(1, 1, 3)

    def vertical_g(act: torch.Tensor) -> float:
        return (act[0, 0, 2] * torch.sin(act[0, 0, 0])).item()

    hard_turn = torch.tensor([[[20.0, 0.0, 0.0]]])  # 3 g horizontally at gain 1.5
    dive = torch.tensor([[[20.0, 0.0, -15.0]]])  # and 1.3 g down: beyond free fall
    for demand, want_g in ((hard_turn, 1.0), (dive, 0.0)):
        prio = velocity_to_action(still, demand, 1.5, limits, vertical_priority=True)
        frozen = velocity_to_action(still, demand, 1.5, limits)
        assert prio[0, 0, 0].item() == pytest.approx(theta_min, abs=1e-6)
        assert vertical_g(prio) == pytest.approx(want_g, abs=1e-5)
        assert vertical_g(frozen) > 1.2  # the norm at the limit's elevation: a climb
    # Within the tilt limit both loops fly the same action.
    gentle = torch.tensor([[[3.0, 1.0, 0.5]]])
    assert torch.equal(
        velocity_to_action(still, gentle, 1.5, limits, vertical_priority=True),
        velocity_to_action(still, gentle, 1.5, limits),
    )


def test_load_factor_is_clamped_to_n_max() -> None:
    limits = VehicleLimits(200.0, 2.0, math.radians(50), 0.01, 0.0)
    act = torch.tensor([[[math.pi / 2, 0.0, 9.0]]])
    vel = torch.zeros(1, 1, 3)
    _, vel, _, _ = step_point_mass(
        torch.zeros(1, 1, 3) + 100,
        vel,
        torch.tensor([[[0.0, 0, 1]]]),
        torch.zeros(1, 1),
        act,
        limits,
        0.1,
        (0, 500),
        None,
    )
    assert vel[0, 0, 2].item() == pytest.approx(GRAVITY_M_S2 * (2.0 - 1.0) * 0.1, rel=1e-3)


def test_capture_needs_count_pursuers_at_once() -> None:
    sc = load_scenario("3v1-fan")
    world = BatchedWorld(sc, 2, seed=0)
    e = world.e_pos[:, 0].clone()
    # Episode 0: two pursuers on the evader; episode 1: only one.
    world.p_pos[0, 0] = e[0]
    world.p_pos[0, 1] = e[0] + torch.tensor([5.0, 0, 0])
    world.p_pos[1, 0] = e[1]
    world.e_vel.zero_()
    res = world.step(_hover(world))
    assert res.outcome.tolist()[0] == Outcome.CAPTURED
    assert res.outcome.tolist()[1] == Outcome.RUNNING
    assert world.capture_time_s()[0].item() == pytest.approx(sc.timing.dt_s)


def test_escape_and_timeout_and_in_place_reset() -> None:
    sc = load_scenario("3v1-fan")
    world = BatchedWorld(sc, 3, seed=0)
    world.e_pos[0, 0, :2] = torch.tensor([sc.arena.radius_m + 10.0, 0.0])
    res = world.step(_hover(world))
    assert res.outcome[0].item() == Outcome.ESCAPED and bool(res.done[0])
    frozen = world.p_pos[0].clone()
    world.step(_hover(world))
    assert torch.equal(world.p_pos[0], frozen), "an ended episode must not move"
    world.step_count[1] = world.max_steps - 1
    res = world.step(_hover(world))
    assert res.outcome[1].item() == Outcome.TIMEOUT and bool(res.truncated[1])
    running_before = world.p_pos[2].clone()
    world.reset(world.outcome != Outcome.RUNNING)
    assert world.outcome.tolist() == [0, 0, 0]
    assert torch.equal(world.p_pos[2], running_before), "reset must leave running episodes alone"


def test_bad_action_shape_is_refused() -> None:
    world = BatchedWorld(load_scenario("5v2"), 4, seed=0)
    with pytest.raises(ValueError, match="shape"):
        world.step(torch.zeros(4, 3, 3))


def test_heuristic_catches_a_slow_evader() -> None:
    """Behavioural: with the evader made slow, the rule-based team always captures."""
    sc = load_scenario("3v1-triangle")
    d = sc.model_dump()
    d["evader"]["v_max_m_s"] = 8.0
    d["evader"]["cruise_speed_m_s"] = 6.0
    slow = type(sc).model_validate(d)
    world = BatchedWorld(slow, 64, seed=3)
    pol = HeuristicPursuer(slow)
    for _ in range(world.max_steps):
        world.step(pol.act(world.team_state()))
        if not world.running.any():
            break
    assert bool((world.outcome == Outcome.CAPTURED).all())
