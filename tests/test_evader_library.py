"""The evader library: threat (the calibrated default), straight, hover, zigzag."""

from __future__ import annotations

import math

import pytest
import torch

from swarmcore import ScenarioError, builtin_scenarios, load_scenario
from swarmcore.evader import EVADER_STRATEGIES, HOVER_MARGIN_M, with_evader
from swarmcore.scenario import Scenario
from swarmcore.world import BatchedWorld, Outcome


def _alone(strategy: str, steps: int, batch: int = 8) -> tuple[BatchedWorld, list[torch.Tensor]]:
    """A 3v1-fan world whose pursuers are out of the team: the evader flies its own course."""
    sc = with_evader(load_scenario("3v1-fan"), strategy)
    world = BatchedWorld(sc, batch, seed=3)
    world.p_active[:] = False
    hover = torch.zeros(batch, sc.n_pursuers, 3)
    hover[..., 0], hover[..., 2] = math.pi / 2, 1.0
    speeds = []
    for _ in range(steps):
        world.step(hover)
        speeds.append(world.e_vel[:, 0].norm(dim=-1).clone())
    return world, speeds


def test_builtin_scenarios_fly_the_threat_evader_and_names_are_checked() -> None:
    assert EVADER_STRATEGIES == ("threat", "straight", "hover", "zigzag")
    for name in builtin_scenarios():
        assert load_scenario(name).evader.strategy == "threat"
    sc = load_scenario("5v2")
    z = with_evader(sc, "zigzag")
    assert z.evader.strategy == "zigzag" and sc.evader.strategy == "threat"
    assert z.model_dump(exclude={"evader"}) == sc.model_dump(exclude={"evader"})
    with pytest.raises(ValueError, match=r"unknown evader 'fast'.*threat, straight, hover, zigzag"):
        with_evader(sc, "fast")


def test_a_scenario_file_picks_its_evader_and_a_bad_one_is_refused(tmp_path) -> None:
    text = load_scenario("3v1-fan").to_toml()
    good = text.replace('strategy = "threat"', 'strategy = "hover"')
    assert Scenario.from_toml(good).evader.strategy == "hover"
    bad = tmp_path / "bad.toml"
    bad.write_text(text.replace('strategy = "threat"', 'strategy = "sneaky"'))
    with pytest.raises(ScenarioError, match=r"evader.strategy.*'threat', 'straight', 'hover'"):
        load_scenario(bad)


def test_straight_cruises_to_its_exit_and_hovers_inside_the_rim() -> None:
    world, speeds = _alone("straight", 1100)
    sc = world.scenario
    # Cruise speed on the way (after the first seconds), stopped at the end.
    assert torch.stack(speeds[20:200]).sub(sc.evader.cruise_speed_m_s).abs().max() < 1.0
    assert float(speeds[-1].max()) < 0.5
    rim = world.e_exit[:, 0, :2].norm(dim=-1)
    target = world.e_exit[:, 0, :2] * ((rim - HOVER_MARGIN_M) / rim).unsqueeze(-1)
    assert float((world.e_pos[:, 0, :2] - target).norm(dim=-1).max()) < 3.0
    assert not bool((world.outcome == int(Outcome.ESCAPED)).any())


def test_hover_holds_its_spawn_point() -> None:
    sc = with_evader(load_scenario("3v1-fan"), "hover")
    home = BatchedWorld(sc, 8, seed=3).e_pos.clone()
    world, speeds = _alone("hover", 600)
    assert float((world.e_pos - home).norm(dim=-1).max()) < 3.0
    assert float(speeds[-1].max()) < 0.5


def test_zigzag_weaves_at_full_speed_toward_its_exit() -> None:
    sc = with_evader(load_scenario("3v1-fan"), "zigzag")
    world = BatchedWorld(sc, 4, seed=1)
    world.p_active[:] = False
    hover = torch.zeros(4, sc.n_pursuers, 3)
    hover[..., 0], hover[..., 2] = math.pi / 2, 1.0
    sides, speeds = [], []
    for _ in range(300):
        world.step(hover)
        if not bool(world.running.all()):
            break
        course = world.e_exit[:, 0, :2] - world.e_pos[:, 0, :2]
        v = world.e_vel[:, 0, :2]
        sides.append(torch.sign(course[:, 0] * v[:, 1] - course[:, 1] * v[:, 0]))
        speeds.append(world.e_vel[:, 0].norm(dim=-1))
    # Full speed on the legs (it slows in the turns between them).
    assert float(torch.stack(speeds[50:]).mean()) > 0.9 * sc.evader.v_max_m_s
    side = torch.stack(sides[30:])  # (T, B): the side of the course it flies on
    assert bool(((side > 0).any(0) & (side < 0).any(0)).all()), "both sides of the course"
    # It gets out (nobody chases it), faster than a straight course at cruise speed would.
    for _ in range(900):
        if not bool(world.running.any()):
            break
        world.step(hover)
    assert bool((world.outcome == int(Outcome.ESCAPED)).all())
