"""Co-evolution of the learned evader (policy.evader_es, scripts/train_evader.py), tiny."""

from __future__ import annotations

import csv
import math
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from policy.evader_es import ESSettings, _EvaderFlat, evader_fitness, train_evader, train_pursuer
from policy.evader_net import EvaderMLP, load_evader
from policy.heuristic import HeuristicPursuer
from policy.learned import load_policy, shipped_checkpoint
from swarmcore import load_scenario
from swarmcore.world import Outcome

ROOT = Path(__file__).resolve().parents[1]


def test_settings_refuse_bad_values_by_name() -> None:
    with pytest.raises(ValueError, match="population must be even and at least 2, got 3"):
        ESSettings(population=3, generations=1)
    with pytest.raises(ValueError, match="give a budget"):
        ESSettings()
    with pytest.raises(ValueError, match="episodes must be at least 1, got 0"):
        ESSettings(episodes=0, generations=1)


def test_fitness_is_survival_then_time_to_capture() -> None:
    o = torch.tensor([int(Outcome.CAPTURED), int(Outcome.CAPTURED), int(Outcome.ESCAPED), 3])
    t = torch.tensor([12.0, 60.0, math.nan, math.nan])
    assert evader_fitness(o, t, 120.0).tolist() == pytest.approx([0.05, 0.25, 1.0, 1.0])


def test_the_batched_forward_flies_each_candidate_its_own_weights() -> None:
    torch.manual_seed(0)
    net = EvaderMLP()
    flat = _EvaderFlat(net)
    flats = torch.stack([flat.vector(), flat.vector() + 0.1])
    obs = torch.randn(2 * 3, 1, 40)
    out = flat.batched(flats, 3)(obs)
    assert torch.allclose(out[:3], net(obs[:3]), atol=1e-6)
    flat.load(flats[1])
    assert torch.allclose(out[3:], net(obs[3:]), atol=1e-6)


def test_an_evader_round_and_a_pursuer_round_write_loadable_checkpoints(tmp_path) -> None:
    base = load_scenario("3v1-fan")  # 15 s episodes: what is tested is the plumbing
    sc = base.model_copy(update={"timing": base.timing.model_copy(update={"max_time_s": 15.0})})
    cfg = ESSettings(population=2, episodes=2, generations=1, probe_every=1, probe_episodes=2)
    best = train_evader(sc, [HeuristicPursuer(sc)], cfg, tmp_path / "ev")
    ev = load_evader(best)
    assert ev.meta["training"]["pool"] == ["heuristic"]
    rows = list(csv.DictReader((tmp_path / "ev" / "metrics.csv").open()))
    assert [r["generation"] for r in rows] == ["1"]
    brnn = load_policy(shipped_checkpoint("brnn", "3v1-fan"), sc)
    before = {k: v.clone() for k, v in brnn.actor.state_dict().items()}
    path = train_pursuer(sc, brnn, [None, ev], cfg, tmp_path / "p")
    tuned = load_policy(path, sc)
    assert tuned.meta["training"]["evaders"] == ["threat", ev.name]
    # The pool's pursuer is not changed by the round that fine-tunes a copy of it.
    assert all(torch.equal(before[k], v) for k, v in brnn.actor.state_dict().items())


def test_the_script_refuses_a_run_without_a_budget(tmp_path) -> None:
    r = subprocess.run(
        [sys.executable, str(ROOT / "scripts" / "train_evader.py"), "--out", str(tmp_path / "x")],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert r.returncode == 2 and "give a budget per round" in r.stderr
