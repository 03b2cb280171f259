"""Evolution-strategies fine-tuning (``policy/es.py``, ``swarmctl finetune``): the batched
actor matches the real one, every candidate flies the same episodes, the gradient
estimate points downhill, and a short real run writes loadable checkpoints."""

from __future__ import annotations

import csv
from pathlib import Path

import pytest
import torch
from pydantic import ValidationError
from typer.testing import CliRunner

from policy.checkpoint import read_checkpoint
from policy.ddpg import make_networks
from policy.es import ESConfig, _Flat, es_gradient
from policy.learned import load_policy
from sitl_mock import load_scenario
from sitl_mock.world import BatchedWorld
from swarmctl.cli import app
from tests.policy_bytes import checkpoint_bytes

torch.set_num_threads(1)
runner = CliRunner()


@pytest.mark.parametrize("algo", ["brnn", "maddpg"])
@pytest.mark.parametrize("n_agents", [3, 5])
def test_batched_forward_is_the_actor(algo: str, n_agents: int) -> None:
    torch.manual_seed(0)
    actor, _ = make_networks(algo, n_agents, 11, 16)  # type: ignore[arg-type]
    flat = _Flat(actor)
    theta = flat.vector()
    thetas = torch.stack((theta, theta + 0.05 * torch.randn_like(theta)))
    obs = torch.randn(2, 7, n_agents, 11)
    got = flat.forward_many(thetas, obs)
    want0 = actor(obs[0])
    flat.load(thetas[1])
    want1 = actor(obs[1])
    assert torch.allclose(got[0], want0, atol=1e-5)
    assert torch.allclose(got[1], want1, atol=1e-5)
    assert not torch.allclose(actor(obs[0]), want0, atol=1e-4)  # the perturbation acts


def test_copies_fly_the_same_episodes() -> None:
    sc = load_scenario("3v1-fan")
    single = BatchedWorld(sc, 4, seed=9)
    tiled = BatchedWorld(sc, 12, seed=9, copies=3)
    torch.manual_seed(1)
    for _ in range(30):
        a = torch.randn(4, 3, 3) * 5
        single.step(a)
        tiled.step(a.repeat(3, 1, 1))
    for c in range(3):
        assert torch.equal(tiled.p_pos[4 * c : 4 * c + 4], single.p_pos)
        assert torch.equal(tiled.e_pos[4 * c : 4 * c + 4], single.e_pos)
    with pytest.raises(ValueError, match="copies"):
        BatchedWorld(sc, 10, copies=3)


def test_gradient_estimate_points_downhill() -> None:
    gen = torch.Generator().manual_seed(0)
    target = torch.randn(40, generator=gen)
    theta = torch.zeros(40)
    eps = torch.randn(500, 40, generator=gen)
    sigma = 0.1

    def score(x: torch.Tensor) -> torch.Tensor:
        return ((x - target) ** 2).sum(-1)

    g = es_gradient(score(theta + sigma * eps), score(theta - sigma * eps), eps, sigma)
    true = 2 * (theta - target)
    cos = torch.nn.functional.cosine_similarity(g, true, dim=0)
    assert cos > 0.8
    # A step against the estimate lowers the score.
    assert score(theta - 0.1 * g / g.norm()) < score(theta)


def test_config_is_validated() -> None:
    with pytest.raises(ValidationError, match="budget"):
        ESConfig(init="x")
    with pytest.raises(ValidationError, match="even"):
        ESConfig(init="x", generations=1, population=5)


def _short_fan(tmp: Path) -> Path:
    sc = load_scenario("3v1-fan")
    short = sc.model_copy(update={"timing": sc.timing.model_copy(update={"max_time_s": 3.0})})
    path = tmp / "short.toml"
    path.write_text(short.to_toml())
    return path


def test_finetune_run_writes_loadable_checkpoints(tmp_path: Path) -> None:
    sc = load_scenario("3v1-fan")
    init = tmp_path / "init.safetensors"
    init.write_bytes(checkpoint_bytes(sc, hidden=8))
    out = tmp_path / "es"
    args = ["finetune", "--scenario", str(_short_fan(tmp_path)), "--init", str(init)]
    args += ["--out", str(out), "--generations", "3", "--population", "4", "--episodes", "3"]
    (tmp_path / "es.toml").write_text("probe_episodes = 3\nprobe_every = 2\nsigma = 0.05\n")
    result = runner.invoke(app, [*args, "--config", str(tmp_path / "es.toml"), "--quiet"])
    assert result.exit_code == 0, result.output
    rows = list(csv.DictReader((out / "metrics.csv").open()))
    assert [int(r["generation"]) for r in rows] == [1, 2, 3]
    # 3 s episodes: none is captured, so every score is the failure cost, 1.5 x 3 s.
    assert all(float(r["score_s"]) == pytest.approx(4.5) for r in rows)
    final = read_checkpoint(out / "final.safetensors")
    assert final.meta["training"]["stage"] == "es"
    assert final.meta["training"]["config"]["population"] == 4
    assert final.meta["scenario"]["name"] == "3v1-fan"
    load_policy(out / "best.safetensors", sc)
    moved = load_policy(out / "final.safetensors", sc)
    start = load_policy(init, sc)
    assert _Flat(moved.actor).vector().ne(_Flat(start.actor).vector()).any()
    # The run directory is protected.
    again = runner.invoke(app, [*args, "--quiet"])
    assert again.exit_code != 0 and "ES run already" in again.output


def test_finetune_refuses_bad_inputs(tmp_path: Path) -> None:
    base = ["finetune", "--scenario", "5v2", "--out", str(tmp_path / "o"), "--generations", "1"]
    r = runner.invoke(app, [*base, "--init", str(tmp_path / "missing.safetensors")])
    assert r.exit_code != 0 and "no such checkpoint" in r.output
    three = tmp_path / "maddpg3.safetensors"
    three.write_bytes(checkpoint_bytes(load_scenario("3v1-fan"), algo="maddpg"))
    r = runner.invoke(app, [*base, "--init", str(three)])
    assert r.exit_code != 0 and "cannot fly 5" in r.output
    r = runner.invoke(app, [*base, "--init", str(three), "--population", "3"])
    assert r.exit_code != 0 and "even" in r.output
