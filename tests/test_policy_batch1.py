"""The BRNN's batch-1 numpy path (policy/batch1.py) against the torch path it stands in for."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch

from policy.action_head import unit_to_action
from policy.batch1 import Batch1Actor, observations_np, unit_to_action_np
from policy.learned import LearnedPolicy, load_policy, shipped_checkpoint
from policy.networks import BRNNActor
from policy.obs import build_observations
from swarmcore import load_scenario
from swarmcore.kinematics import VehicleLimits
from swarmcore.world import TeamState, limits_of

torch.set_num_threads(1)

RTOL, ATOL = 1e-5, 1e-5  # float32 against float64: the torch path runs in float32


def _state(rng: np.random.Generator, n_p: int, n_e: int) -> TeamState:
    """One team anywhere in and around a 1200 m arena; some pursuers inactive and some
    evaders captured (a few states with none left, or every pursuer lost)."""

    def f32(a: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(a[None]).to(torch.float32)

    p_active = rng.random(n_p) > 0.25
    e_active = rng.random(n_e) > 0.3
    if rng.random() < 0.05:
        p_active[:] = False
    return TeamState(
        p_pos=f32(rng.uniform((-1300, -1300, 20), (1300, 1300, 320), (n_p, 3))),
        p_vel=f32(rng.uniform(-22, 22, (n_p, 3))),
        p_rpy=f32(rng.uniform(-1.2, 1.2, (n_p, 3))),
        p_active=torch.from_numpy(p_active[None]),
        e_pos=f32(rng.uniform((-1300, -1300, 20), (1300, 1300, 320), (n_e, 3))),
        e_vel=f32(rng.uniform(-22, 22, (n_e, 3))),
        e_active=torch.from_numpy(e_active[None]),
        t_s=torch.zeros(1),
    )


def _np(state: TeamState) -> list[np.ndarray]:
    return [
        state.p_pos[0].numpy().astype(np.float64),
        state.p_vel[0].numpy().astype(np.float64),
        state.p_rpy[0].numpy().astype(np.float64),
        state.p_active[0].numpy(),
        state.e_pos[0].numpy().astype(np.float64),
        state.e_vel[0].numpy().astype(np.float64),
        state.e_active[0].numpy(),
    ]


def _close_actions(got: np.ndarray, want: np.ndarray) -> None:
    """Elevation and load factor to float32 tolerance; the azimuth on the circle (an
    output on the ±π seam may land on either end), to the same tolerance of the network's
    unit output, which the head scales by π for the azimuth (a 3v1-triangle actor's
    float32 rounding reached 1.04e-5 rad there)."""
    np.testing.assert_allclose(got[..., [0, 2]], want[..., [0, 2]], rtol=RTOL, atol=ATOL)
    dpsi = np.angle(np.exp(1j * (got[..., 1] - want[..., 1])))
    np.testing.assert_allclose(dpsi, 0.0, atol=math.pi * ATOL)


def _shipped(name: str) -> LearnedPolicy:
    path = shipped_checkpoint("brnn", name)
    assert path is not None
    return load_policy(path, load_scenario(name))


@pytest.mark.parametrize("name", ["3v1-fan", "3v1-triangle", "5v2"])
def test_shipped_brnn_batch1_is_the_torch_path(name: str) -> None:
    pol = _shipped(name)
    sc = load_scenario(name)
    rng = np.random.default_rng(11)
    # The trained team, a smaller one (ally slots beyond the team: missing) and a larger
    # one (more allies than slots), fewer evaders than slots too.
    sizes = [(sc.n_pursuers, sc.n_evaders), (2, 1), (1, sc.n_evaders), (sc.n_pursuers + 2, 3)]
    with torch.inference_mode():
        for n_p, n_e in sizes:
            for _ in range(40):
                state = _state(rng, n_p, n_e)
                # An observation with a velocity memory (the 5v2 BRNN's) reads its average:
                # here a random one.
                seen = dataclasses.replace(state, e_vel_avg=_state(rng, n_p, n_e).e_vel)
                avg = seen.e_vel_avg[0].numpy().astype(np.float64)  # type: ignore[union-attr]
                obs_t = build_observations(seen, pol.spec)[0].numpy()
                obs_n = observations_np(*_np(seen), pol.spec, avg)
                np.testing.assert_allclose(obs_n, obs_t, rtol=RTOL, atol=ATOL)
                pol.batch1 = False
                want = pol.act(state)
                pol.batch1 = True
                got = pol.act(state)
                assert got.dtype == want.dtype and got.shape == want.shape
                _close_actions(got.numpy(), want.numpy())


def test_batch1_actor_matches_a_random_network() -> None:
    """Weights off the trained ones' scale, for the GRU's gates at their extremes."""
    torch.manual_seed(3)
    actor = BRNNActor(n_features=23, hidden=16).eval()
    with torch.no_grad():
        for p in actor.parameters():
            p.mul_(3.0)
    fast = Batch1Actor(actor)
    rng = np.random.default_rng(5)
    for n in (1, 2, 7):
        obs = rng.normal(size=(n, 23))
        with torch.inference_mode():
            want = actor(torch.from_numpy(obs[None]).to(torch.float32))[0].numpy()
        np.testing.assert_allclose(fast(obs), want, rtol=RTOL, atol=ATOL)


@pytest.mark.parametrize("head", ["thrust", "angles"])
def test_unit_to_action_np(head: str) -> None:
    lim: VehicleLimits = limits_of(load_scenario("5v2").pursuer)
    rng = np.random.default_rng(2)
    unit = rng.uniform(-1.3, 1.3, (500, 3))  # outside [-1, 1] too: clamped
    unit[:10, :2] = 0.0  # straight up and down: the azimuth of a vertical thrust
    want = unit_to_action(torch.from_numpy(unit).to(torch.float32), lim, head).numpy()  # type: ignore[arg-type]
    _close_actions(unit_to_action_np(unit, lim, head), want)


def test_batches_and_maddpg_take_the_torch_path() -> None:
    pol = _shipped("5v2")
    rng = np.random.default_rng(0)
    states = [_state(rng, 5, 2) for _ in range(3)]
    fields = [
        f.name for f in dataclasses.fields(TeamState) if getattr(states[0], f.name) is not None
    ]
    batch = TeamState(**{k: torch.cat([getattr(s, k) for s in states]) for k in fields})
    with torch.inference_mode():
        got = pol.act(batch)
        for b, s in enumerate(states):
            _close_actions(got[b].numpy(), pol.act(s)[0].numpy())
    path = shipped_checkpoint("maddpg", "5v2")
    assert path is not None
    assert load_policy(path, load_scenario("5v2"))._batch1 is None
    assert not math.isnan(float(got.sum()))
