"""The learned evader: the world's network hook, its observation, checkpoints, ``eval``."""

from __future__ import annotations

import json
import math
import re

import pytest
import torch

from policy.evader_net import (
    EvaderMLP,
    EvaderSpecError,
    evader_meta,
    load_evader,
    resolve_evader,
    save_evader,
    shipped_evader,
)
from policy.evaluate import evaluate
from policy.heuristic import HeuristicPursuer
from policy.learned import shipped_checkpoint
from swarmcore import load_scenario
from swarmcore.evader import (
    EVADER_OBS_FEATURES,
    EVADER_OBS_PURSUERS,
    EVADER_STRATEGIES,
    EVADERS,
    evader_observation,
    with_evader,
)
from swarmcore.scenario import Scenario
from swarmcore.world import BatchedWorld, Outcome


def _learned(name: str = "3v1-fan") -> Scenario:
    return with_evader(load_scenario(name), "learned")


def _wild_net(seed: int = 0, gain: float = 5.0) -> EvaderMLP:
    """Random weights, scaled so the outputs saturate: the most the network can ask."""
    torch.manual_seed(seed)
    net = EvaderMLP()
    with torch.no_grad():
        for p in net.parameters():
            p.mul_(gain)
    return net.eval()


def _checkpoint(tmp_path, net: EvaderMLP | None = None, name: str = "ev.safetensors"):
    sc = _learned()
    net = net or _wild_net()
    return save_evader(tmp_path / name, net, evader_meta(sc, net.hidden, {"stage": "test"}))


def _fly(world: BatchedWorld, steps: int):
    pol = HeuristicPursuer(world.scenario)
    trace = []
    with torch.no_grad():
        for _ in range(steps):
            world.step(pol.act(world.observed_state()))
            trace.append((world.e_pos.clone(), world.e_vel.clone(), world.outcome.clone()))
    return trace


def test_the_library_names_learned_and_the_world_needs_its_network() -> None:
    assert (*EVADER_STRATEGIES, "learned") == EVADERS
    sc = _learned()
    with pytest.raises(ValueError, match=r"flies the learned evader: give its network"):
        BatchedWorld(sc, 4)
    with pytest.raises(ValueError, match=r"flies the learned evader only.*'threat'"):
        BatchedWorld(load_scenario("3v1-fan"), 4, evader_policy=_wild_net())
    bad = BatchedWorld(sc, 4, evader_policy=lambda obs: obs[..., :3])
    with pytest.raises(ValueError, match=r"evader network must return shape \(4, 1, 4\)"):
        bad.step(torch.zeros(4, 3, 3))


@pytest.mark.parametrize("name", ["3v1-fan", "5v2"])
def test_a_random_evader_keeps_the_speed_cap_and_the_altitude_band(name: str) -> None:
    sc = _learned(name)
    world = BatchedWorld(sc, 32, seed=5, evader_policy=_wild_net(gain=20.0))
    lo, hi = sc.arena.alt_min_m, sc.arena.alt_max_m
    for pos, vel, outcome in _fly(world, 600):
        assert float(vel.norm(dim=-1).max()) <= sc.evader.v_max_m_s * (1 + 1e-5)
        assert float(pos[..., 2].min()) >= lo and float(pos[..., 2].max()) <= hi
        # Beyond the rim only where the episode ends right there as an escape.
        beyond = (pos[..., :2].norm(dim=-1) > sc.arena.radius_m).any(dim=1)
        assert bool((outcome[beyond] == int(Outcome.ESCAPED)).all())
    assert bool((world.outcome != int(Outcome.RUNNING)).any())


def test_an_evader_that_commands_too_much_speed_is_capped_by_the_command() -> None:
    """Outputs beyond the unit ball (or NaN) ask for no more than v_max."""
    sc = _learned()
    world = BatchedWorld(sc, 8, seed=2, evader_policy=lambda o: torch.full((*o.shape[:2], 4), 9.0))
    world.p_active[:] = False  # alone: it flies its own command
    for _pos, vel, _ in _fly(world, 150):
        assert float(vel.norm(dim=-1).max()) <= sc.evader.v_max_m_s * (1 + 1e-5)
    nan = BatchedWorld(
        sc, 8, seed=2, evader_policy=lambda o: torch.full((*o.shape[:2], 4), math.nan)
    )
    for pos, vel, _ in _fly(nan, 20):
        assert bool(torch.isfinite(pos).all() and torch.isfinite(vel).all())


def test_the_same_seed_flies_the_same_episodes_and_deploys_as_the_scripted_world() -> None:
    sc = _learned()
    net = _wild_net(seed=3, gain=2.0)
    a = _fly(BatchedWorld(sc, 16, seed=9, evader_policy=net), 200)
    b = _fly(BatchedWorld(sc, 16, seed=9, evader_policy=net), 200)
    for (pa, va, oa), (pb, vb, ob) in zip(a, b, strict=True):
        assert torch.equal(pa, pb) and torch.equal(va, vb) and torch.equal(oa, ob)
    learned = BatchedWorld(sc, 16, seed=9, evader_policy=net)
    threat = BatchedWorld(load_scenario("3v1-fan"), 16, seed=9)
    assert torch.equal(learned.e_pos, threat.e_pos) and torch.equal(learned.p_pos, threat.p_pos)


def test_the_observation_is_in_the_exit_frame_and_lists_the_nearest_pursuers_first() -> None:
    sc = load_scenario("5v2")
    w = BatchedWorld(sc, 6, seed=1)
    w.p_vel = torch.randn_like(w.p_vel)
    w.p_active[0, 2] = False
    args = (w.e_pos, w.e_vel, w.e_exit, w.p_pos, w.p_vel, w.p_active, w.t_s)
    obs = evader_observation(sc, *args)
    assert obs.shape == (6, 2, EVADER_OBS_FEATURES)
    # Turning the whole world about z changes nothing the evader sees.
    a = 0.7
    rot = torch.tensor(
        [[math.cos(a), -math.sin(a), 0.0], [math.sin(a), math.cos(a), 0.0], [0, 0, 1]]
    )
    turned = [x @ rot.T if x.dim() == 3 else x for x in args]
    assert torch.allclose(evader_observation(sc, *turned), obs, atol=1e-5)
    slots = obs[..., 8:].reshape(6, 2, EVADER_OBS_PURSUERS, 8)
    dist = slots[..., 6]
    assert bool((dist[..., :-1] <= dist[..., 1:]).all())  # nearest first
    assert bool((slots[..., 7] == 1).all())  # 5 pursuers (4 active in episode 0): 4 slots
    dist_true = (w.e_pos.unsqueeze(2) - w.p_pos.unsqueeze(1)).norm(dim=-1)
    dist_true[0, :, 2] = math.inf
    near = dist_true.sort(dim=-1).values[..., :EVADER_OBS_PURSUERS] / sc.arena.radius_m
    assert torch.allclose(dist, near, atol=1e-6)
    # A 3-pursuer scenario leaves the fourth slot empty.
    w3 = BatchedWorld(load_scenario("3v1-fan"), 2, seed=1)
    o3 = evader_observation(
        w3.scenario, w3.e_pos, w3.e_vel, w3.e_exit, w3.p_pos, w3.p_vel, w3.p_active, w3.t_s
    )
    assert bool((o3[..., 8 + 3 * 8 :] == 0).all())


def test_a_checkpoint_round_trips_and_bad_ones_are_refused_by_name(tmp_path) -> None:
    net = _wild_net(seed=4, gain=1.0)
    path = _checkpoint(tmp_path, net)
    ev = load_evader(path)
    obs = torch.randn(3, 1, EVADER_OBS_FEATURES)
    assert torch.equal(ev(obs), net(obs))
    assert load_evader(ev.to_bytes())(obs).equal(ev(obs))
    brnn = shipped_checkpoint("brnn", "3v1-fan")
    with pytest.raises(EvaderSpecError, match=r"algo 'brnn' is not a learned evader"):
        resolve_evader(brnn, _learned())
    junk = tmp_path / "junk.safetensors"
    junk.write_bytes(b"nope")
    with pytest.raises(EvaderSpecError, match=r"junk.safetensors.*too short to be safetensors"):
        resolve_evader(junk, _learned())
    meta = evader_meta(_learned(), 32, {})
    meta["observation"]["layout"] = "evader-obs-v0"
    old = save_evader(tmp_path / "old.safetensors", net, meta)
    with pytest.raises(EvaderSpecError, match=r"layout 'evader-obs-v0'; this code builds"):
        resolve_evader(old, _learned())
    wide = save_evader(
        tmp_path / "wide.safetensors", EvaderMLP(16), evader_meta(_learned(), 32, {})
    )
    with pytest.raises(EvaderSpecError, match=r"weights do not fit the evader network"):
        resolve_evader(wide, _learned())
    mine = _learned().model_dump()
    mine["name"] = "my-arena"
    with pytest.raises(
        EvaderSpecError, match=r"no learned evader is shipped for scenario 'my-arena'"
    ):
        resolve_evader(None, Scenario.model_validate(mine))


def test_evaluate_flies_the_learned_evader_on_the_scripted_seeds(tmp_path) -> None:
    sc = _learned()
    ev = load_evader(_checkpoint(tmp_path, _wild_net(seed=6, gain=1.0)), name="learned:x")
    pol = HeuristicPursuer(sc)
    (r,) = evaluate(sc, [pol], episodes=12, seed=4, evader=ev)
    world = BatchedWorld(sc, 12, seed=4, evader_policy=ev)
    with torch.inference_mode():
        for _ in range(world.max_steps):
            world.step(pol.act(world.observed_state()))
            if not bool(world.running.any()):
                break
    assert r.successes == int((world.outcome == int(Outcome.CAPTURED)).sum())
    assert r.evader == "learned:x"
    with pytest.raises(ValueError, match=r"a learned evader was given but 3v1-fan flies"):
        evaluate(load_scenario("3v1-fan"), [pol], episodes=2, evader=ev)


def _flat(text: str) -> str:
    return re.sub(r"\s+", " ", text)


def _invoke(*args: str):
    from typer.testing import CliRunner

    from swarmctl.cli import app

    argv = ["eval", "--episodes", "4", "--scenario", "3v1-fan", "--policy", "heuristic", *args]
    return CliRunner().invoke(app, argv, env={"COLUMNS": "200"})


def test_eval_flies_a_learned_evader_checkpoint(tmp_path) -> None:
    path = _checkpoint(tmp_path, _wild_net(seed=1, gain=1.0))
    r = _invoke("--evader", "learned", "--evader-checkpoint", str(path), "--json")
    assert r.exit_code == 0, r.output
    rows = [json.loads(line) for line in r.output.splitlines() if line.startswith("{")]
    assert [row["evader"] for row in rows] == ["learned:ev.safetensors"]


def test_eval_refuses_bad_learned_evader_options_by_name(tmp_path) -> None:
    junk = tmp_path / "junk.safetensors"
    junk.write_bytes(b"\x00" * 4)
    r = _invoke("--evader", "learned", "--evader-checkpoint", str(junk))
    assert r.exit_code == 2 and "too short to be safetensors" in _flat(r.output), r.output
    r = _invoke("--evader", "zigzag", "--evader-checkpoint", str(junk))
    assert r.exit_code == 2
    assert "--evader-checkpoint flies the learned evader; --evader is 'zigzag'" in _flat(r.output)
    r = _invoke(
        "--evader", "learned", "--evader-checkpoint", str(shipped_checkpoint("brnn", "3v1-fan"))
    )
    assert r.exit_code == 2 and "is not a learned evader" in _flat(r.output), r.output
    if shipped_evader("5v2") is None:
        r = _invoke("--evader", "learned", "--scenario", "5v2")
        assert r.exit_code == 2 and "no learned evader is shipped for scenario '5v2'" in _flat(
            r.output
        )


def test_the_shipped_evader_loads_by_default_and_keeps_the_limits() -> None:
    sc = _learned("3v1-fan")
    ev = resolve_evader(None, sc)
    assert ev.name == "learned" and ev.meta["algo"] == "evader-mlp"
    assert (
        ev.meta["scenario"] == "3v1-fan@v1" and sum(p.numel() for p in ev.net.parameters()) < 5000
    )
    world = BatchedWorld(sc, 16, seed=0, evader_policy=ev)
    lo, hi = sc.arena.alt_min_m, sc.arena.alt_max_m
    for pos, vel, _ in _fly(world, 300):
        assert float(vel.norm(dim=-1).max()) <= sc.evader.v_max_m_s * (1 + 1e-5)
        assert float(pos[..., 2].min()) >= lo and float(pos[..., 2].max()) <= hi
    r = _invoke("--evader", "learned", "--json")
    assert r.exit_code == 0, r.output
    rows = [json.loads(line) for line in r.output.splitlines() if line.startswith("{")]
    assert [row["evader"] for row in rows] == ["learned"]
