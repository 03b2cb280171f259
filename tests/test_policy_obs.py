"""Observation builder: shape, layout, normalisation, ordering and masking."""

from __future__ import annotations

import math

import pytest
import torch

from policy.obs import ALLY_FEATURES, EVADER_FEATURES, SELF_FEATURES, ObsSpec, build_observations
from swarmcore import builtin_scenarios, load_scenario
from swarmcore.world import BatchedWorld, TeamState

torch.set_num_threads(1)


def _state(**over: torch.Tensor) -> TeamState:
    """Two pursuers and two evaders in one episode, at hand-picked places."""
    base = dict(
        p_pos=torch.tensor([[[0.0, 0.0, 160.0], [100.0, 0.0, 160.0]]]),
        p_vel=torch.tensor([[[10.0, 0.0, 0.0], [0.0, 0.0, 0.0]]]),
        p_rpy=torch.zeros(1, 2, 3),
        p_active=torch.tensor([[True, True]]),
        e_pos=torch.tensor([[[0.0, 600.0, 160.0], [0.0, 300.0, 160.0]]]),
        e_vel=torch.tensor([[[0.0, 20.0, 0.0], [0.0, 0.0, 0.0]]]),
        e_active=torch.tensor([[True, True]]),
        t_s=torch.zeros(1),
    )
    base.update(over)
    return TeamState(**base)


def _spec() -> ObsSpec:
    return ObsSpec(
        n_ally_slots=1,
        n_evader_slots=2,
        pos_scale_m=1200.0,
        alt_mid_m=160.0,
        alt_half_m=140.0,
        vel_scale_m_s=20.0,
        near_scale_m=100.0,
    )


def _feat(obs: torch.Tensor, spec: ObsSpec, agent: int, name: str) -> float:
    return float(obs[0, agent, spec.feature_names().index(name)])


@pytest.mark.parametrize("name", builtin_scenarios())
def test_shape_and_finite_for_every_scenario(name: str) -> None:
    sc = load_scenario(name)
    world = BatchedWorld(sc, 7, seed=3)
    obs = build_observations(world.team_state(), sc)
    spec = ObsSpec.from_scenario(sc)
    assert obs.shape == (7, sc.n_pursuers, spec.n_features)
    assert len(spec.feature_names()) == spec.n_features
    assert bool(torch.isfinite(obs).all())
    # Deployed inside the arena: normalised positions are of order one, not 50.
    assert float(obs.abs().max()) <= 2.0


def test_layout_counts() -> None:
    spec = _spec()
    assert spec.n_features == len(SELF_FEATURES) + len(ALLY_FEATURES) + 2 * len(EVADER_FEATURES)
    assert ObsSpec.from_meta(spec.to_meta()) == spec


def test_meta_with_other_layout_is_refused() -> None:
    meta = _spec().to_meta()
    meta["feature_names"] = meta["feature_names"][::-1]
    with pytest.raises(ValueError, match="feature names"):
        ObsSpec.from_meta(meta)


def test_normalisation_values() -> None:
    spec = _spec()
    obs = build_observations(_state(), spec)
    assert _feat(obs, spec, 0, "self.vx") == pytest.approx(0.5)
    assert _feat(obs, spec, 0, "self.z") == pytest.approx(0.0)
    assert _feat(obs, spec, 1, "self.x") == pytest.approx(100.0 / 1200.0)
    assert _feat(obs, spec, 0, "ally0.dx") == pytest.approx(100.0 / 1200.0)  # other minus self
    assert _feat(obs, spec, 0, "ally0.dvx") == pytest.approx(-0.5)
    assert _feat(obs, spec, 0, "ally0.present") == 1.0


def test_evaders_nearest_first() -> None:
    spec = _spec()
    obs = build_observations(_state(), spec)
    # The evader at 300 m is nearer than the one at 600 m, though listed second.
    assert _feat(obs, spec, 0, "evader0.dy") == pytest.approx(300.0 / 1200.0)
    assert _feat(obs, spec, 0, "evader0.uy") == pytest.approx(1.0)
    assert _feat(obs, spec, 0, "evader0.near") == pytest.approx(math.exp(-3.0))
    assert _feat(obs, spec, 0, "evader1.dy") == pytest.approx(600.0 / 1200.0)
    assert _feat(obs, spec, 0, "evader1.dvy") == pytest.approx(1.0)
    assert _feat(obs, spec, 0, "evader1.r") == pytest.approx(0.5)


def test_captured_evader_is_masked_and_sorted_last() -> None:
    spec = _spec()
    obs = build_observations(_state(e_active=torch.tensor([[True, False]])), spec)
    assert _feat(obs, spec, 0, "evader0.dy") == pytest.approx(600.0 / 1200.0)
    names = spec.feature_names()
    slot1 = [i for i, n in enumerate(names) if n.startswith("evader1.")]
    assert bool((obs[0, 0, slot1] == 0).all())


def test_inactive_pursuer_row_and_slot_are_zero() -> None:
    spec = _spec()
    obs = build_observations(_state(p_active=torch.tensor([[True, False]])), spec)
    assert bool((obs[0, 1] == 0).all())
    assert _feat(obs, spec, 0, "self.active") == 1.0
    assert _feat(obs, spec, 0, "ally0.present") == 0.0
    assert _feat(obs, spec, 0, "ally0.dx") == 0.0


def test_smaller_team_than_trained_pads_slots() -> None:
    spec = ObsSpec(
        n_ally_slots=4,
        n_evader_slots=3,
        pos_scale_m=1200.0,
        alt_mid_m=160.0,
        alt_half_m=140.0,
        vel_scale_m_s=20.0,
        near_scale_m=100.0,
    )
    obs = build_observations(_state(), spec)
    assert obs.shape == (1, 2, spec.n_features)
    assert _feat(obs, spec, 0, "ally1.present") == 0.0
    assert _feat(obs, spec, 0, "evader2.present") == 0.0
