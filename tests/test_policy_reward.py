"""Reward: the stages of eq. 10, the tracking sign, capture and escape terms, the config."""

from __future__ import annotations

import math

import pytest
import torch
from pydantic import ValidationError

from policy.reward import RewardConfig, compute_reward, distance_reward
from swarmcore import load_scenario
from swarmcore.world import StepResult, TeamState

torch.set_num_threads(1)
CFG = RewardConfig()
D_NEAR = 30.0


@pytest.mark.parametrize(
    ("d_m", "expected"),
    [
        (2000.0, 0.0),  # beyond D_far
        (800.0, CFG.r_far),  # at D_far
        (400.0, CFG.r_far * 800.0 / 400.0),
        (250.0, CFG.r_mid),  # at D_mid
        (100.0, CFG.r_mid * 250.0 / 100.0),
        (30.0, CFG.r_near),  # at D_near
        (20.0, CFG.r_near * 1.5),
        (1.0, CFG.r_near * CFG.near_cap),  # capped
        (math.inf, 0.0),
    ],
)
def test_stage_values(d_m: float, expected: float) -> None:
    got = distance_reward(torch.tensor([d_m]), CFG, D_NEAR)
    assert float(got) == pytest.approx(expected)


def test_each_stage_pays_more_than_the_one_before_at_its_threshold() -> None:
    just_in = distance_reward(torch.tensor([799.0, 249.0, 29.0]), CFG, D_NEAR)
    assert float(just_in[0]) < float(just_in[1]) < float(just_in[2])


def test_stage_order_is_validated() -> None:
    with pytest.raises(ValidationError, match="r_far < r_mid < r_near"):
        RewardConfig(r_far=0.5, r_mid=0.3, r_near=1.0)
    with pytest.raises(ValidationError, match="d_mid_m"):
        RewardConfig(d_mid_m=900.0)
    with pytest.raises(ValidationError):
        RewardConfig(unknown=1.0)  # type: ignore[call-arg]


def _state(p_vel_x: float) -> TeamState:
    return TeamState(
        p_pos=torch.tensor([[[0.0, 0.0, 100.0]]]),
        p_vel=torch.tensor([[[p_vel_x, 0.0, 0.0]]]),
        p_rpy=torch.zeros(1, 1, 3),
        p_active=torch.tensor([[True]]),
        e_pos=torch.tensor([[[1000.0, 0.0, 100.0]]]),
        e_vel=torch.zeros(1, 1, 3),
        e_active=torch.tensor([[True]]),
        t_s=torch.zeros(1),
    )


def _step(captured: bool = False, escaped: bool = False) -> StepResult:
    f = torch.tensor([False])
    return StepResult(
        outcome=torch.zeros(1, dtype=torch.long),
        done=f,
        captured_now=torch.tensor([[captured]]),
        escaped_now=torch.tensor([[escaped]]),
        truncated=f,
    )


def test_tracking_rewards_closing_and_penalises_opening() -> None:
    sc = load_scenario("3v1-fan")
    closing = compute_reward(_state(20.0), _state(20.0), _step(), sc, CFG)
    opening = compute_reward(_state(-20.0), _state(-20.0), _step(), sc, CFG)
    assert float(closing) == pytest.approx(CFG.track_weight)
    assert float(opening) == pytest.approx(-CFG.track_weight)


def test_capture_and_escape_terms() -> None:
    sc = load_scenario("3v1-fan")
    base = float(compute_reward(_state(0.0), _state(0.0), _step(), sc, CFG))
    cap = float(compute_reward(_state(0.0), _state(0.0), _step(captured=True), sc, CFG))
    esc = float(compute_reward(_state(0.0), _state(0.0), _step(escaped=True), sc, CFG))
    assert cap - base == pytest.approx(CFG.capture_reward)
    assert esc - base == pytest.approx(CFG.escape_penalty)
