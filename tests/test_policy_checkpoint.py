"""Checkpoints: round trip, and every kind of bad file fails with its own error."""

from __future__ import annotations

import json
import struct
from pathlib import Path

import pytest
import torch
from safetensors.torch import save_file

from policy.checkpoint import read_checkpoint, write_checkpoint
from policy.errors import (
    CheckpointCorrupt,
    CheckpointError,
    CheckpointIncompatible,
    CheckpointNonFinite,
)
from policy.learned import LearnedPolicy, load_policy, shipped_checkpoint
from policy.registry import PolicySpecError, resolve_policy
from policy.train import TrainConfig, _Run
from swarmcore import builtin_scenarios, load_scenario
from swarmcore.world import BatchedWorld

torch.set_num_threads(1)


def _export(tmp_path: Path, algo: str = "brnn", scenario: str = "3v1-fan") -> Path:
    cfg = TrainConfig(scenario=scenario, algo=algo, episodes=1, n_envs=2, hidden=16)  # type: ignore[arg-type]
    run = _Run(cfg, load_scenario(scenario), tmp_path)
    return run.save_actor(f"{algo}.safetensors", {"probe_success": 0.5})


@pytest.mark.parametrize("algo", ["brnn", "maddpg"])
def test_round_trip_acts_like_the_saved_actor(tmp_path: Path, algo: str) -> None:
    path = _export(tmp_path, algo)
    sc = load_scenario("3v1-fan")
    ck = read_checkpoint(path)
    for key in (
        "architecture",
        "observation",
        "action",
        "teams",
        "scenario",
        "training",
        "git_commit",
        "evaluation",
    ):
        assert key in ck.meta
    assert ck.meta["scenario"] == {"name": "3v1-fan", "version": sc.version, "dt_s": sc.timing.dt_s}
    assert ck.meta["observation"]["feature_names"][0] == "self.x"
    pol = load_policy(path, sc)
    pol2 = load_policy(path.read_bytes(), sc)
    state = BatchedWorld(sc, 4, seed=1).team_state()
    a1, a2 = pol.act(state), pol2.act(state)
    assert a1.shape == (4, 3, 3)
    assert torch.equal(a1, a2)
    low = torch.tensor(pol.limits.bounds.low())
    high = torch.tensor(pol.limits.bounds.high())
    assert bool(((a1 >= low - 1e-5) & (a1 <= high + 1e-5)).all())


def test_registry_resolves_paths(tmp_path: Path) -> None:
    path = _export(tmp_path)
    pol = resolve_policy(str(path), load_scenario("3v1-fan"))
    assert isinstance(pol, LearnedPolicy)
    with pytest.raises(PolicySpecError, match=r"no such|cannot read"):
        resolve_policy(str(tmp_path / "missing.safetensors"), load_scenario("3v1-fan"))
    with pytest.raises(PolicySpecError, match="unknown policy"):
        resolve_policy("nonsense", load_scenario("3v1-fan"))


def test_brnn_flies_a_smaller_team(tmp_path: Path) -> None:
    pol = load_policy(_export(tmp_path, "brnn", "5v2"), load_scenario("3v1-fan"))
    state = BatchedWorld(load_scenario("3v1-fan"), 2, seed=0).team_state()
    assert pol.act(state).shape == (2, 3, 3)


def test_truncated(tmp_path: Path) -> None:
    data = _export(tmp_path).read_bytes()
    for cut in (4, 100, len(data) - 10):
        with pytest.raises(CheckpointCorrupt, match=r"too short|truncated|unreadable"):
            read_checkpoint(data[:cut])


def test_garbled_header(tmp_path: Path) -> None:
    data = bytearray(_export(tmp_path).read_bytes())
    data[10:30] = b"\xff" * 20
    with pytest.raises(CheckpointCorrupt, match="not valid JSON"):
        read_checkpoint(bytes(data))


def test_foreign_safetensors_file(tmp_path: Path) -> None:
    path = tmp_path / "foreign.safetensors"
    save_file({"w": torch.zeros(3)}, str(path))
    with pytest.raises(CheckpointCorrupt, match="not a swarmctl checkpoint"):
        read_checkpoint(path)


def test_nan_weights(tmp_path: Path) -> None:
    ck = read_checkpoint(_export(tmp_path))
    tensors = dict(ck.tensors)
    key = next(iter(tensors))
    bad = tensors[key].clone()
    bad.view(-1)[0] = float("nan")
    tensors[key] = bad
    path = write_checkpoint(tmp_path / "nan.safetensors", tensors, ck.meta)
    with pytest.raises(CheckpointNonFinite) as info:
        read_checkpoint(path)
    assert info.value.tensor == key


def _rewrite_meta(tmp_path: Path, change: dict[str, object], algo: str = "brnn") -> Path:
    ck = read_checkpoint(_export(tmp_path, algo))
    return write_checkpoint(tmp_path / "changed.safetensors", ck.tensors, {**ck.meta, **change})


def test_wrong_format_version(tmp_path: Path) -> None:
    data = bytearray(_export(tmp_path).read_bytes())
    (n,) = struct.unpack("<Q", data[:8])
    header = json.loads(data[8 : 8 + n])
    meta = json.loads(header["__metadata__"]["swarmctl"])
    meta["format"] = 99
    header["__metadata__"]["swarmctl"] = json.dumps(meta)
    raw = json.dumps(header).encode()
    raw += b" " * (-len(raw) % 8)
    blob = struct.pack("<Q", len(raw)) + raw + bytes(data[8 + n :])
    with pytest.raises(CheckpointIncompatible, match="format 99"):
        read_checkpoint(blob)


def test_shapes_that_do_not_fit(tmp_path: Path) -> None:
    path = _rewrite_meta(tmp_path, {"architecture": {"n_features": 39, "hidden": 32}})
    with pytest.raises(CheckpointIncompatible, match="do not fit"):
        load_policy(path, load_scenario("3v1-fan"))


def test_other_vehicle_limits(tmp_path: Path) -> None:
    ck = read_checkpoint(_export(tmp_path))
    meta = dict(ck.meta)
    meta["action"] = {**meta["action"], "n_max": 3.5}
    path = write_checkpoint(tmp_path / "limits.safetensors", ck.tensors, meta)
    with pytest.raises(CheckpointIncompatible, match="n_max"):
        load_policy(path, load_scenario("3v1-fan"))


def test_maddpg_needs_its_team_size(tmp_path: Path) -> None:
    path = _export(tmp_path, "maddpg", "3v1-fan")
    with pytest.raises(CheckpointIncompatible, match="cannot fly 5"):
        load_policy(path, load_scenario("5v2"))


def test_missing_file(tmp_path: Path) -> None:
    with pytest.raises(CheckpointError, match="cannot read"):
        read_checkpoint(tmp_path / "nope.safetensors")


@pytest.mark.parametrize("algo", ["brnn", "maddpg"])
@pytest.mark.parametrize("name", builtin_scenarios())
def test_shipped_checkpoints_load_and_fly(algo: str, name: str) -> None:
    sc = load_scenario(name)
    path = shipped_checkpoint(algo, name)
    assert path is not None, f"no {algo} checkpoint shipped for {name}"
    pol = resolve_policy(algo, sc)
    assert pol.name == algo
    ck = read_checkpoint(path)
    assert ck.meta["scenario"]["name"] == name
    assert ck.meta["scenario"]["version"] == sc.version
    act = pol.act(BatchedWorld(sc, 2, seed=0).team_state())
    assert act.shape == (2, sc.n_pursuers, 3)
    assert bool(torch.isfinite(act).all())
