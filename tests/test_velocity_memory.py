"""The evaders' velocity memory (policy/memory.py) and the observation that reads it."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from test_engage_cli import _run, _short_scenario
from test_policy_batch1 import _close_actions, _np, _state
from test_policy_es import _finetune

from policy.batch1 import observations_np
from policy.checkpoint import Checkpoint, read_checkpoint, write_checkpoint
from policy.errors import CheckpointIncompatible
from policy.learned import LearnedPolicy, load_policy, shipped_checkpoint
from policy.memory import VelocityMemory, widen_checkpoint
from policy.obs import EVADER_FEATURES, ObsSpec, build_observations
from swarmcore import load_scenario
from swarmcore.world import BatchedWorld, TeamState
from swarmctl.hotswap import validate_checkpoint

CHECKPOINTS = Path(__file__).resolve().parent.parent / "policy" / "checkpoints"

torch.set_num_threads(1)


def _at(state: TeamState, t: float, vel: list[float]) -> TeamState:
    b = state.t_s.shape[0]
    e_vel = torch.tensor(vel, dtype=torch.float32).expand(b, state.e_vel.shape[1], 3).clone()
    return dataclasses.replace(state, t_s=torch.full((b,), t), e_vel=e_vel)


def test_the_average_follows_the_velocity_and_restarts_with_each_episode() -> None:
    base = _state(np.random.default_rng(0), 3, 2)
    mem = VelocityMemory(4.0)
    first = mem(_at(base, 0.0, [10.0, 0.0, 0.0]))
    assert first.e_vel_avg is not None and torch.equal(first.e_vel_avg, first.e_vel)
    # A step to a constant velocity: the gap closes by exp(-t / tau), whatever the steps.
    for k in range(1, 21):
        st = mem(_at(base, 0.2 * k, [0.0, 10.0, 0.0]))
    assert st.e_vel_avg is not None
    want = 10.0 * math.exp(-4.0 / 4.0)
    assert float(st.e_vel_avg[0, 0, 0]) == pytest.approx(want, rel=1e-5)
    assert float(st.e_vel_avg[0, 0, 1]) == pytest.approx(10.0 - want, rel=1e-5)
    # Time that goes back (a new episode) restarts it at the velocity of that step.
    again = mem(_at(base, 0.0, [0.0, 0.0, 5.0]))
    assert again.e_vel_avg is not None and torch.equal(again.e_vel_avg, again.e_vel)


def test_each_row_restarts_on_its_own() -> None:
    mem = VelocityMemory(8.0)
    state = BatchedWorld(load_scenario("5v2"), 3, seed=0).observed_state()
    mem(state)
    moved = dataclasses.replace(state, t_s=torch.tensor([0.1, 0.0, 0.1]), e_vel=state.e_vel + 4.0)
    out = mem(moved).e_vel_avg
    assert out is not None
    assert torch.equal(out[1], moved.e_vel[1])  # row 1 restarted
    alpha = 1.0 - math.exp(-0.1 / 8.0)
    torch.testing.assert_close(out[0], state.e_vel[0] + alpha * 4.0)
    # Another batch size restarts every row; no memory: the state as it is.
    assert torch.equal(mem(state.rows(torch.tensor([0]))).e_vel_avg, state.e_vel[:1])  # type: ignore[arg-type]
    assert VelocityMemory(0.0)(state) is state
    for bad in (-1.0, math.nan, math.inf):
        with pytest.raises(ValueError, match="time constant"):
            VelocityMemory(bad)


def _spec(memory_s: float = 8.0) -> ObsSpec:
    return dataclasses.replace(ObsSpec.from_scenario(load_scenario("5v2")), vel_memory_s=memory_s)


def test_the_layout_without_memory_is_the_old_one() -> None:
    spec = ObsSpec.from_scenario(load_scenario("5v2"))
    assert spec.vel_memory_s == 0 and spec.evader_features == EVADER_FEATURES
    meta = read_checkpoint(WITHOUT_MEMORY["maddpg"]).meta["observation"]
    assert "vel_memory_s" not in meta  # trained before the memory: read as none
    assert ObsSpec.from_meta(meta) == spec
    assert ObsSpec.from_meta(meta).feature_names() == meta["feature_names"]
    wide = _spec()
    assert wide.n_features == spec.n_features + 3 * spec.n_evader_slots
    assert wide.feature_names()[-3:] == ["evader1.mdvx", "evader1.mdvy", "evader1.mdvz"]
    assert ObsSpec.from_meta(wide.to_meta()) == wide
    with pytest.raises(ValueError, match="vel_memory_s -1"):
        _spec(-1.0)


def test_the_observation_reads_the_average_relative_to_self() -> None:
    spec = _spec()
    state = BatchedWorld(load_scenario("5v2"), 2, seed=1).observed_state()
    with pytest.raises(ValueError, match="VelocityMemory"):
        build_observations(state, spec)
    avg = torch.zeros_like(state.e_vel)
    avg[..., 0] = 7.0
    obs = build_observations(dataclasses.replace(state, e_vel_avg=avg), spec)
    names = spec.feature_names()
    # The nearest evader of pursuer 0 in episode 0.
    d = (state.e_pos[0] - state.p_pos[0, 0]).norm(dim=-1)
    near = int(d.argmin())
    want = (avg[0, near] - state.p_vel[0, 0]) / spec.vel_scale_m_s
    got = obs[0, 0, [names.index(f"evader0.mdv{c}") for c in "xyz"]]
    torch.testing.assert_close(got, want)
    # The rest of the observation is the one without memory.
    old = build_observations(state, dataclasses.replace(spec, vel_memory_s=0.0))
    keep = [names.index(n) for n in ObsSpec.from_scenario(load_scenario("5v2")).feature_names()]
    torch.testing.assert_close(obs[..., keep], old)
    # A captured evader's slot is zeros, its memory too.
    gone = dataclasses.replace(state, e_vel_avg=avg, e_active=torch.zeros_like(state.e_active))
    obs = build_observations(gone, spec)
    assert not obs[..., [names.index(f"evader1.mdv{c}") for c in "xyz"]].any()


def test_batch1_reads_the_memory_as_the_torch_path() -> None:
    spec = _spec(4.0)
    rng = np.random.default_rng(4)
    for n_p, n_e in ((5, 2), (2, 1), (7, 3)):
        for _ in range(30):
            st = _state(rng, n_p, n_e)
            avg = torch.from_numpy(rng.uniform(-22, 22, (1, n_e, 3))).to(torch.float32)
            st = dataclasses.replace(st, e_vel_avg=avg)
            want = build_observations(st, spec)[0].numpy()
            got = observations_np(*_np(st), spec, avg[0].numpy().astype(np.float64))
            np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)
    with pytest.raises(ValueError, match="e_vel_avg"):
        observations_np(*_np(st), spec)


#: Checkpoints trained without the memory, and their scenarios: the shipped 3v1-fan BRNN
#: and the 5v2 MADDPG shipped before its memory stage (every 5v2 and 3v1-triangle
#: checkpoint shipped now has one).
WITHOUT = {"brnn": "3v1-fan", "maddpg": "5v2"}
WITHOUT_MEMORY = {
    "brnn": shipped_checkpoint("brnn", "3v1-fan"),
    "maddpg": CHECKPOINTS / "candidates" / "maddpg-5v2-without-memory.safetensors",
}


def _widened(algo: str = "brnn", memory_s: float = 8.0) -> tuple[Checkpoint, Checkpoint]:
    path = WITHOUT_MEMORY[algo]
    assert path is not None
    ckpt = read_checkpoint(path)
    tensors, meta = widen_checkpoint(ckpt, memory_s)
    return ckpt, Checkpoint(meta=meta, tensors=tensors, source="widened")


@pytest.mark.parametrize("algo", ["brnn", "maddpg"])
def test_a_widened_policy_flies_as_the_original(algo: str) -> None:
    sc = load_scenario(WITHOUT[algo])
    ckpt, wide = _widened(algo)
    assert "vel_memory_s" not in ckpt.meta["observation"]
    assert wide.meta["observation"]["vel_memory_s"] == 8.0
    n_more = 3 * sc.n_evaders
    assert wide.meta["architecture"]["n_features"] == ObsSpec.from_scenario(sc).n_features + n_more
    old, new = LearnedPolicy(ckpt, sc), LearnedPolicy(wide, sc)
    for batch in (4, 1):  # the torch path, then (BRNN) batch 1 in numpy
        world = BatchedWorld(sc, batch, seed=2)
        for _ in range(60):
            st = world.observed_state()
            a_old, a_new = old.act(st), new.act(st)
            # The same numbers, up to the order of float32 sums (zero products added).
            _close_actions(a_new.numpy(), a_old.numpy())
            world.step(a_old)
        assert new.memory.avg is not None  # it was kept all along


def test_widening_twice_and_a_different_memory() -> None:
    _, wide = _widened()
    tensors, _meta = widen_checkpoint(wide, 8.0)
    assert all(torch.equal(tensors[k], v) for k, v in wide.tensors.items())
    with pytest.raises(CheckpointIncompatible, match="8 s velocity memory, not 4 s"):
        widen_checkpoint(wide, 4.0)
    with pytest.raises(ValueError, match="time constant"):
        widen_checkpoint(wide, 0.0)


def test_hot_swap_takes_a_policy_with_memory(tmp_path: Path) -> None:
    _, wide = _widened()
    path = write_checkpoint(tmp_path / "wide.safetensors", wide.tensors, wide.meta)
    sc = load_scenario(WITHOUT["brnn"])
    pol = validate_checkpoint(path.read_bytes(), sc)  # metadata, weights, a trial inference
    assert pol.spec.vel_memory_s == 8.0 and pol.memory.avg is not None
    assert load_policy(path, sc).spec.vel_memory_s == 8.0


def test_finetune_with_a_memory_starts_from_the_widened_init(tmp_path: Path) -> None:
    out = tmp_path / "es"
    rows = _finetune(tmp_path, out, toml="vel_memory_s = 4.0\n")
    assert len(rows) == 3
    start = read_checkpoint(out / "init.safetensors")
    assert start.meta["observation"]["vel_memory_s"] == 4.0
    sc = load_scenario("3v1-fan")
    for name in ("best.safetensors", "final.safetensors"):
        pol = load_policy(out / name, sc)
        assert pol.spec.vel_memory_s == 4.0
        assert pol.meta["training"]["config"]["vel_memory_s"] == 4.0
    # The memory's columns start at zero and the run moved them.
    names = pol.spec.feature_names()
    cols = [i for i, n in enumerate(names) if ".mdv" in n]
    w0 = start.tensors["actor.net.encoder.0.weight"][:, cols]
    assert not w0.any() and pol.actor.net.encoder[0].weight[:, cols].any()


async def test_the_bridge_flies_a_widened_policy_as_the_original(tmp_path: Path) -> None:
    """Through the real bridge and the embedded mock in lockstep: the memory is kept from
    the engagement's telemetry, and a widened policy's engagement is the original's."""
    path = shipped_checkpoint("brnn", "3v1-fan")
    assert path is not None
    tensors, meta = widen_checkpoint(read_checkpoint(path), 8.0)
    wide = write_checkpoint(tmp_path / "wide.safetensors", tensors, meta)
    sc = _short_scenario(tmp_path)
    results = []
    for policy in (path, wide):
        args = ["engage", "--scenario", str(sc), "--policy", str(policy), "--seed", "3"]
        code, out, err = await _run(*args, "--speedup", "max", "--json")
        assert code == 0, err
        results.append(json.loads(out))
    old, new = results
    assert new["policy"] == "brnn:wide.safetensors" and new["outcome"] == "captured"
    # The same engagement (a last-bit difference of a float32 sum could move it a tick).
    for a, b in zip(new["evaders"], old["evaders"], strict=True):
        assert a["id"] == b["id"]
        assert a["captured_at_s"] == pytest.approx(b["captured_at_s"], abs=0.25)
    assert abs(new["loop"]["ticks"] - old["loop"]["ticks"]) <= 2
    assert new["loop"]["policy_errors"] == 0


def test_batch1_averages_as_the_batched_path() -> None:
    """The bridge's batch-1 numpy path and the batched torch path: the same numbers, step
    by step, through a restart."""
    world = BatchedWorld(load_scenario("5v2"), 2, seed=3)
    one, many = VelocityMemory(8.0), VelocityMemory(8.0)
    for k in range(80):
        if k == 50:
            world = BatchedWorld(load_scenario("5v2"), 2, seed=4)  # t back to 0
        st = world.observed_state()
        a = one(st.rows(torch.tensor([1]))).e_vel_avg
        b = many(st).e_vel_avg
        assert a is not None and b is not None and a.dtype == b.dtype
        torch.testing.assert_close(a[0], b[1], rtol=1e-6, atol=1e-6)
        world.step(torch.zeros_like(st.p_pos) + torch.tensor([0.3, 0.0, 1.0]))
