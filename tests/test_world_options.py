"""The world's options: domain randomisation and pursuers leaving the team."""

from __future__ import annotations

import math

import pytest
import torch
from pydantic import ValidationError

from policy.heuristic import HeuristicPursuer
from swarmcore import load_scenario
from swarmcore.randomization import RandomizationConfig
from swarmcore.team_loss import TeamDropout, TeamLoss, check_team_loss, parse_team_loss
from swarmcore.world import BatchedWorld

IDENTITY = RandomizationConfig(
    v_max_scale=(1.0, 1.0),
    attitude_tau_scale=(1.0, 1.0),
    thrust_scale=(1.0, 1.0),
    latency_s=(0.0, 0.0),
    obs_pos_sigma_m=(0.0, 0.0),
    obs_vel_sigma_m_s=(0.0, 0.0),
    dropout_prob=(0.0, 0.0),
)


def _fly(world: BatchedWorld, steps: int) -> list[torch.Tensor]:
    pol = HeuristicPursuer(world.scenario)
    out = []
    for _ in range(steps):
        world.step(pol.act(world.observed_state()))
        out.append(torch.cat((world.p_pos, world.e_pos), 1).clone())
    return out


def _hover(world: BatchedWorld) -> torch.Tensor:
    a = torch.zeros(world.batch, world.scenario.n_pursuers, 3)
    a[..., 0], a[..., 1], a[..., 2] = math.pi / 2, world.p_yaw, 1.0
    return a


def test_options_that_change_nothing_leave_the_seeded_world_bit_identical() -> None:
    sc = load_scenario("3v1-triangle")
    plain = _fly(BatchedWorld(sc, 16, seed=5), 150)
    same = BatchedWorld(
        sc, 16, seed=5, randomization=IDENTITY, team_loss=TeamLoss(count=1, at_s=1e6)
    )
    assert all(torch.equal(a, b) for a, b in zip(plain, _fly(same, 150), strict=True))


def test_randomized_draws_are_per_episode_within_range_and_seeded() -> None:
    sc = load_scenario("5v2")
    rz = RandomizationConfig()
    a = BatchedWorld(sc, 256, seed=1, randomization=rz)
    b = BatchedWorld(sc, 256, seed=1, randomization=rz)
    plain = BatchedWorld(sc, 256, seed=1)
    assert torch.equal(a.p_pos, plain.p_pos), "deployments are the seed's"
    v = a.rz_v_max_m_s.flatten() / sc.pursuer.v_max_m_s
    assert 0.85 <= float(v.min()) < 0.9 and 1.1 < float(v.max()) <= 1.15
    assert torch.equal(a.rz_thrust, b.rz_thrust) and torch.equal(a.rz_delay, b.rz_delay)
    assert set(a.rz_delay.tolist()) == {0, 1, 2}
    assert float(a.rz_thrust.min()) >= 0.8 and float(a.rz_thrust.max()) <= 1.2
    # In-place reset redraws only the episodes reset.
    old = a.rz_thrust.clone()
    mask = torch.zeros(256, dtype=torch.bool)
    mask[:10] = True
    a.reset(mask)
    assert torch.equal(a.rz_thrust[10:], old[10:]) and not torch.equal(a.rz_thrust[:10], old[:10])


def test_latency_delays_commands_by_whole_steps() -> None:
    sc = load_scenario("3v1-fan")
    late = BatchedWorld(
        sc, 4, seed=2, randomization=IDENTITY.model_copy(update={"latency_s": (0.2, 0.2)})
    )
    now = BatchedWorld(sc, 4, seed=2)
    cmds = [_hover(now)] * 2
    for k in range(30):
        a = _hover(now)
        a[..., 0] = math.radians(60.0)
        a[..., 1] = 0.1 * k
        a[..., 2] = 1.5
        cmds.append(a)
    for k in range(30):
        late.step(cmds[k + 2])
        now.step(cmds[k])
    assert torch.allclose(late.p_pos, now.p_pos, atol=1e-4)


def test_thrust_error_and_top_speed_change_the_vehicle() -> None:
    sc = load_scenario("3v1-fan")
    strong = BatchedWorld(
        sc, 4, seed=0, randomization=IDENTITY.model_copy(update={"thrust_scale": (1.2, 1.2)})
    )
    z0 = strong.p_pos[..., 2].clone()
    for _ in range(30):
        strong.step(_hover(strong))
    assert float((strong.p_pos[..., 2] - z0).min()) > 5.0, "20 % more thrust climbs"
    slow = BatchedWorld(
        sc, 8, seed=0, randomization=IDENTITY.model_copy(update={"v_max_scale": (0.5, 0.5)})
    )
    pol = HeuristicPursuer(sc)
    top = 0.0
    for _ in range(200):
        slow.step(pol.act(slow.observed_state()))
        top = max(top, float(slow.p_vel.norm(dim=-1).max()))
    assert 9.0 < top <= 0.5 * sc.pursuer.v_max_m_s + 1e-4


def test_observation_noise_and_stale_telemetry() -> None:
    sc = load_scenario("3v1-fan")
    noisy = BatchedWorld(
        sc,
        64,
        seed=0,
        randomization=IDENTITY.model_copy(update={"obs_pos_sigma_m": (4.0, 4.0)}),
    )
    err = noisy.observed_state().p_pos - noisy.p_pos
    assert 3.0 < float(err.std()) < 5.0
    assert torch.equal(noisy.team_state().p_pos, noisy.p_pos), "the true state is untouched"
    stale = BatchedWorld(
        sc, 64, seed=0, randomization=IDENTITY.model_copy(update={"dropout_prob": (0.9, 0.9)})
    )
    before = stale.observed_state()
    stale.step(HeuristicPursuer(sc).act(before))
    after = stale.observed_state()
    kept = (after.p_pos == before.p_pos).all(-1).float().mean()
    assert 0.8 < float(kept) < 0.97
    assert not torch.equal(stale.p_pos, before.p_pos)


def test_randomization_config_refuses_bad_values_by_name() -> None:
    with pytest.raises(ValidationError, match="latncy_s"):
        RandomizationConfig(latncy_s=(0, 0.1))  # type: ignore[call-arg]
    with pytest.raises(ValidationError, match=r"thrust_scale: low \(1.2\) is above high"):
        RandomizationConfig(thrust_scale=(1.2, 0.8))
    with pytest.raises(ValidationError, match=r"dropout_prob.*outside"):
        RandomizationConfig(dropout_prob=(0.0, 1.0))


def test_team_loss_takes_pursuers_out_from_its_time() -> None:
    sc = load_scenario("5v2")
    world = BatchedWorld(sc, 64, seed=0, team_loss=TeamLoss(count=2, at_s=3.0))
    pol = HeuristicPursuer(sc)
    frozen = None
    while float(world.t_s[0]) < 6.0:
        if float(world.t_s[0]) < 3.0 - 1e-6:
            assert bool(world.p_active.all())
        world.step(pol.act(world.observed_state()))
        if float(world.t_s[0]) >= 3.0 - 1e-6:
            assert (~world.p_active).sum(1).eq(2).all(), "two out in every episode"
            if frozen is None:
                frozen = world.p_pos[~world.p_active].clone()
    assert torch.equal(world.p_pos[~world.p_active], frozen), "they stop where they are"
    lost = ~world.p_active
    assert len({tuple(r) for r in lost.int().tolist()}) > 3, "random pursuers per episode"
    again = BatchedWorld(sc, 64, seed=0, team_loss=TeamLoss(count=2, at_s=0.0))
    assert torch.equal(~again.p_active, lost), "the same pursuers for the same seed"


def test_named_pursuer_loss_is_the_bench_mechanism() -> None:
    sc = load_scenario("5v2")
    pol = HeuristicPursuer(sc)
    old = BatchedWorld(sc, 32, seed=4)
    new = BatchedWorld(sc, 32, seed=4, team_loss=TeamLoss(count=1, at_s=10.0, pursuers=(0,)))
    for _ in range(400):
        old.p_active[:, 0] &= old.t_s < 10.0  # what bench_team_loss did by hand
        old.step(pol.act(old.team_state()))
        new.step(pol.act(new.observed_state()))
    assert torch.equal(old.outcome, new.outcome) and torch.equal(old.p_pos, new.p_pos)


def test_training_dropout_draws_random_pursuers_and_times() -> None:
    sc = load_scenario("5v2")
    world = BatchedWorld(
        sc, 512, seed=0, team_loss=TeamDropout(prob=0.5, max_count=2, at_s=(5.0, 20.0))
    )
    at = world.p_lost_at_s
    n_lost = torch.isfinite(at).sum(1)
    assert 0.4 < float((n_lost > 0).float().mean()) < 0.6
    assert set(n_lost.tolist()) == {0, 1, 2}
    t = at[torch.isfinite(at)]
    assert float(t.min()) >= 5.0 and float(t.max()) <= 20.0
    none = BatchedWorld(sc, 64, seed=0, team_loss=TeamDropout(prob=0.0))
    assert not bool(torch.isfinite(none.p_lost_at_s).any())


def test_team_loss_values_are_checked() -> None:
    assert parse_team_loss("1@10") == TeamLoss(count=1, at_s=10.0)
    assert parse_team_loss(" 2 @ 7.5s ") == TeamLoss(count=2, at_s=7.5)
    for bad in ("1", "a@3", "1@-2", "0@10", "1@inf"):
        with pytest.raises(ValueError, match="team loss"):
            parse_team_loss(bad)
    with pytest.raises(ValueError, match=r"leaves 1 of 3v1-fan's 3 pursuers.*capture.count"):
        check_team_loss(TeamLoss(count=2, at_s=1), 3, 2, "3v1-fan")
    with pytest.raises(ValueError, match=r"pursuers \[7\]"):
        check_team_loss(TeamLoss(count=1, at_s=1, pursuers=(7,)), 5, 2, "5v2")
    # What is wrong, named: a negative time, more pursuers than the team has.
    with pytest.raises(ValueError, match="S is a time from the start, at least 0"):
        parse_team_loss("1@-2")
    with pytest.raises(ValueError, match="team loss of 9: 5v2 has only 5 pursuers"):
        check_team_loss(TeamLoss(count=9, at_s=10), 5, 2, "5v2")
    with pytest.raises(ValueError, match="max_count of 4"):
        BatchedWorld(load_scenario("5v2"), 4, team_loss=TeamDropout(max_count=4))
    with pytest.raises(ValidationError, match="at_s"):
        TeamDropout(at_s=(10.0, 5.0))
    with pytest.raises(ValidationError, match="prob"):
        TeamDropout(prob=1.5)
