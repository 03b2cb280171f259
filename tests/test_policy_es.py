"""Evolution-strategies fine-tuning (``policy/es.py``, ``swarmctl finetune``): the batched
actor matches the real one, every candidate flies the same episodes, the gradient
estimate points downhill, and a short real run writes loadable checkpoints."""

from __future__ import annotations

import csv
import math
from pathlib import Path

import pytest
import torch
from policy_bytes import checkpoint_bytes
from pydantic import ValidationError
from typer.testing import CliRunner

from policy.candidates import FlatActor
from policy.checkpoint import read_checkpoint
from policy.ddpg import make_networks
from policy.es import ESConfig, _within_bar, distance_left_m, es_gradient, fly_candidates
from policy.learned import load_policy
from swarmcore import load_scenario
from swarmcore.world import BatchedWorld
from swarmctl.cli import app

torch.set_num_threads(1)
runner = CliRunner()


@pytest.mark.parametrize("algo", ["brnn", "maddpg"])
@pytest.mark.parametrize("n_agents", [3, 5])
def test_batched_forward_is_the_actor(algo: str, n_agents: int) -> None:
    torch.manual_seed(0)
    actor, _ = make_networks(algo, n_agents, 11, 16)  # type: ignore[arg-type]
    flat = FlatActor(actor)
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


def _close_fan(tmp: Path) -> Path:
    """3v1-fan with 4 s episodes from 60 m and a 50 m capture radius: even an untrained
    actor captures now and then, so candidates' scores differ."""
    sc = load_scenario("3v1-fan")
    dep = sc.deployment.model_copy(
        update={"range_m": 60.0, "position_jitter_m": 20.0, "spread_deg": 60.0}
    )
    close = sc.model_copy(
        update={
            "deployment": dep,
            "timing": sc.timing.model_copy(update={"max_time_s": 4.0}),
            "capture": sc.capture.model_copy(update={"radius_m": 50.0}),
        }
    )
    path = tmp / "close.toml"
    path.write_text(close.to_toml())
    return path


def _finetune(tmp: Path, out: Path, *extra: str, toml: str = "") -> list[dict[str, str]]:
    sc = load_scenario("3v1-fan")
    init = tmp / "init.safetensors"
    init.write_bytes(checkpoint_bytes(sc, hidden=8))
    conf = tmp / f"{out.name}.toml"
    conf.write_text("probe_episodes = 8\nprobe_every = 2\nsigma = 0.05\n" + toml)
    args = ["finetune", "--scenario", str(_close_fan(tmp)), "--init", str(init)]
    args += ["--out", str(out), "--generations", "3", "--population", "6", "--episodes", "6"]
    result = runner.invoke(app, [*args, "--config", str(conf), "--quiet", *extra])
    assert result.exit_code == 0, result.output
    return list(csv.DictReader((out / "metrics.csv").open()))


def test_finetune_run_writes_loadable_checkpoints(tmp_path: Path) -> None:
    sc = load_scenario("3v1-fan")
    out = tmp_path / "es"
    rows = _finetune(tmp_path, out)
    assert [int(r["generation"]) for r in rows] == [1, 2, 3]
    # A score is a capture time (at most 4 s) or the failure cost, 1.5 x 4 s.
    assert all(0 < float(r["score_s"]) <= 6.0 for r in rows)
    assert all(r["probe_success"] != "nan" for r in rows[1:])
    final = read_checkpoint(out / "final.safetensors")
    assert final.meta["training"]["stage"] == "es"
    assert final.meta["training"]["config"]["population"] == 6
    assert final.meta["scenario"]["name"] == "3v1-fan"
    load_policy(out / "best.safetensors", sc)
    moved = FlatActor(load_policy(out / "final.safetensors", sc).actor).vector()
    start = FlatActor(load_policy(tmp_path / "init.safetensors", sc).actor).vector()
    assert moved.ne(start).any()
    # The same seed gives the same run, step for step; the run directory is protected.
    again = FlatActor(load_policy(_finetune_again(tmp_path), sc).actor).vector()
    assert torch.equal(again, moved)
    args = ["finetune", "--scenario", "3v1-fan", "--init", str(tmp_path / "init.safetensors")]
    r = runner.invoke(app, [*args, "--out", str(out), "--generations", "1", "--quiet"])
    assert r.exit_code != 0 and "ES run already" in r.output


def _finetune_again(tmp: Path) -> Path:
    _finetune(tmp, tmp / "es2")
    return tmp / "es2" / "final.safetensors"


def test_tied_scores_take_no_step() -> None:
    eps = torch.randn(4, 10)
    same = torch.full((4,), 6.0)
    assert torch.equal(es_gradient(same, same, eps, 0.1), torch.zeros(10))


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
    (tmp_path / "bad.toml").write_text("sigmaa = 0.1\n")
    r = runner.invoke(app, [*base, "--init", str(three), "--config", str(tmp_path / "bad.toml")])
    assert r.exit_code != 0 and "invalid fine-tuning options" in r.output and "sigmaa" in r.output
    (tmp_path / "broken.toml").write_text("sigma = \n")
    r = runner.invoke(app, [*base, "--init", str(three), "--config", str(tmp_path / "broken.toml")])
    assert r.exit_code != 0 and "broken.toml" in r.output


MIXTURE = "[evaders]\nthreat = 1.0\nstraight = 1.0\nzigzag = 2.0\n"


def test_evader_mixture_is_validated() -> None:
    ok = ESConfig(init="x", generations=1, evaders={"threat": 1, "zigzag": 0.5})
    assert ok.evaders == {"threat": 1.0, "zigzag": 0.5}
    for evaders, words in (
        ({"zigzog": 1.0}, ["zigzog", "threat, straight, hover, zigzag"]),
        ({"threat": 1.0, "learned": 1.0}, ["'learned'", "its network"]),
        ({}, ["at least one"]),
        ({"zigzag": 0.0}, ["'zigzag'", "positive", "0.0"]),
        ({"straight": -1.0}, ["'straight'", "-1.0"]),
        ({"hover": float("nan")}, ["'hover'", "nan"]),
        ({"threat": float("inf")}, ["'threat'", "inf"]),
    ):
        with pytest.raises(ValidationError) as info:
            ESConfig(init="x", generations=1, evaders=evaders)
        for word in words:
            assert word in str(info.value), (evaders, str(info.value))


def test_finetune_refuses_a_bad_mixture(tmp_path: Path) -> None:
    init = tmp_path / "init.safetensors"
    init.write_bytes(checkpoint_bytes(load_scenario("3v1-fan"), hidden=8))
    base = ["finetune", "--scenario", "3v1-fan", "--init", str(init), "--generations", "1"]
    for text, words in (
        ("[evaders]\nthreat = 1.0\nzigzog = 1.0\n", ["evaders", "zigzog"]),
        ("[evaders]\nzigzag = -2.0\n", ["evaders", "'zigzag'", "-2.0"]),
        ("[evaders]\nzigzag = 'a lot'\n", ["evaders.zigzag", "number"]),
        ("evaders = ['threat', 'zigzag']\n", ["evaders"]),
    ):
        conf = tmp_path / "mix.toml"
        conf.write_text(text)
        out = tmp_path / "never"
        r = runner.invoke(app, [*base, "--out", str(out), "--config", str(conf), "--quiet"])
        assert r.exit_code != 0 and "invalid fine-tuning options" in r.output, r.output
        for word in words:
            assert word in r.output, (text, r.output)
        assert not out.exists()  # refused before anything was written


def test_mixture_run_is_deterministic_and_scores_the_weighted_mean(tmp_path: Path) -> None:
    sc = load_scenario("3v1-fan")
    rows = _finetune(tmp_path, tmp_path / "mix", toml=MIXTURE)
    # The same mixture written in another order: the same run (the library's order).
    shuffled = "[evaders]\nzigzag = 2.0\nthreat = 1.0\nstraight = 1.0\n"
    again = _finetune(tmp_path, tmp_path / "mix2", toml=shuffled)
    assert rows == [{**r, "wall_s": a["wall_s"]} for r, a in zip(again, rows, strict=True)]
    moved = FlatActor(load_policy(tmp_path / "mix" / "final.safetensors", sc).actor).vector()
    twin = FlatActor(load_policy(tmp_path / "mix2" / "final.safetensors", sc).actor).vector()
    assert torch.equal(moved, twin)
    for r in rows:
        mean = (
            float(r["threat_score_s"])
            + float(r["straight_score_s"])
            + 2 * float(r["zigzag_score_s"])
        ) / 4
        assert float(r["score_s"]) == pytest.approx(mean, rel=1e-6)
        probed = [float(r[f"{e}_probe_success"]) for e in ("threat", "straight", "zigzag")]
        assert float(r["probe_success"]) == min(probed)  # the worst evader's
    # The evaders are flown: their scores differ, and the step is not the threat-only one.
    assert len({r["threat_score_s"] for r in rows} | {r["zigzag_score_s"] for r in rows}) > 1
    plain = FlatActor(load_policy(_finetune_again(tmp_path), sc).actor).vector()
    assert not torch.equal(plain, moved)
    best = read_checkpoint(tmp_path / "mix" / "best.safetensors")
    assert best.meta["training"]["config"]["evaders"] == {
        "threat": 1.0,
        "straight": 1.0,
        "zigzag": 2.0,
    }
    assert set(best.meta["evaluation"]["probe_by_evader"]) == {"threat", "straight", "zigzag"}
    assert best.meta["training"]["episodes"] % (3 * 7 * 6) == 0  # 3 evaders x 7 candidates x 6


def test_a_mixture_of_the_scenarios_own_evader_is_the_plain_run(tmp_path: Path) -> None:
    sc = load_scenario("3v1-fan")
    rows = _finetune(tmp_path, tmp_path / "own", "--seed", "3", toml="[evaders]\nthreat = 2.0\n")
    plain = _finetune(tmp_path, tmp_path / "plain", "--seed", "3")
    assert [r["score_s"] for r in rows] == [r["score_s"] for r in plain]
    a = FlatActor(load_policy(tmp_path / "own" / "final.safetensors", sc).actor).vector()
    b = FlatActor(load_policy(tmp_path / "plain" / "final.safetensors", sc).actor).vector()
    assert torch.equal(a, b)


@pytest.mark.parametrize("algo", ["brnn", "maddpg"])
def test_the_actor_computes_only_the_running_episodes(algo: str) -> None:
    """``forward_many(..., running)``: each candidate's running episodes get the actions
    the whole batch would give them, bit for bit (a product's row does not depend on how
    many rows it has, from ``MIN_ROWS`` up), ended ones zeros; a candidate with none
    running, or a batch smaller than ``MIN_ROWS``, is no special case."""
    torch.manual_seed(0)
    actor, _ = make_networks(algo, 3, 11, 16)  # type: ignore[arg-type]
    flat = FlatActor(actor)
    theta = flat.vector()
    thetas = theta + 0.05 * torch.randn(4, theta.numel())
    obs = torch.randn(4, 20, 3, 11)
    running = torch.rand(4, 20) < torch.tensor([[0.9], [0.3], [0.0], [0.6]])
    running[0, :3] = True
    with torch.inference_mode():
        whole = flat.forward_many(thetas, obs)
        got = flat.forward_many(thetas, obs, running)
        assert torch.equal(got[running], whole[running])
        assert torch.equal(got[~running], torch.zeros_like(got[~running]))
        every = torch.ones(4, 20, dtype=torch.bool)
        assert torch.equal(flat.forward_many(thetas, obs, every), whole)
        few = running[:, :5]
        assert torch.equal(flat.forward_many(thetas, obs[:, :5], few)[few], whole[:, :5][few])


def test_observations_of_the_running_rows_are_the_whole_batchs_rows() -> None:
    """``fly_candidates`` builds the observations of ``running_rows``'s episodes only:
    each row is the one the whole batch's observations have, bit for bit (every feature is
    per episode), on a randomised world mid-flight (noise, stale telemetry, lost pursuers,
    captured evaders); each candidate's running episodes come first, in order."""
    from policy.candidates import MIN_ROWS, running_rows
    from policy.obs import build_observations
    from swarmcore.randomization import RandomizationConfig
    from swarmcore.team_loss import TeamDropout

    sc = load_scenario("5v2")
    c, e = 3, 24
    world = BatchedWorld(
        sc, c * e, seed=5, copies=c, randomization=RandomizationConfig(), team_loss=TeamDropout()
    )
    torch.manual_seed(2)
    for _ in range(150):
        world.step(torch.randn(c * e, 5, 3) * 5)
    world.e_active[::3, 0] = False  # some evaders captured
    state = world.observed_state()
    assert not bool(state.p_active.all())  # the dropout took some pursuers out
    whole = build_observations(state, sc)
    running = torch.rand(c, e) < torch.tensor([[0.8], [0.2], [0.0]])  # the last: none left
    one = torch.zeros(c, e, dtype=torch.bool)
    one[0, 5] = True
    for sub in (running, one):
        rows = running_rows(sub)
        assert rows is not None
        assert rows.shape == (c, max(int(sub.sum(dim=1).max()), MIN_ROWS))
        for k in range(c):
            n = int(sub[k].sum())
            assert torch.equal(rows[k, :n], sub[k].nonzero().view(-1))
        idx = (rows + torch.arange(c).unsqueeze(1) * e).view(-1)
        assert torch.equal(build_observations(state.rows(idx), sc), whole[idx])
    assert running_rows(torch.ones(c, e, dtype=torch.bool)) is None


def test_distance_left_is_what_the_capture_rule_still_had_to_close() -> None:
    """5v2 needs two pursuers within 25 m: an evader's distance left is its second-nearest
    active pursuer's beyond the radius; a captured evader, or one inside, adds nothing."""
    sc = load_scenario("5v2")
    world = BatchedWorld(sc, 2, seed=0)
    world.p_pos = torch.zeros(2, 5, 3)
    world.p_pos[:, :, 0] = torch.tensor([0.0, 100.0, 200.0, 300.0, 400.0])
    world.e_pos = torch.zeros(2, 2, 3)
    world.e_pos[:, 1, 0] = 400.0
    world.p_active = torch.ones(2, 5, dtype=torch.bool)
    world.p_active[1, 1] = False  # the second-nearest of evader 0 is now 200 m away
    world.e_active = torch.tensor([[True, True], [True, False]])
    left = distance_left_m(world)
    assert torch.allclose(left, torch.tensor([(100 - 25) + (100 - 25), 200 - 25.0]))


def test_the_distance_fail_score_ranks_failures() -> None:
    """Constant: every failure scores ``fail_cost_s``, so candidates that all fail tie and
    ES takes no step; distance: the same plus the distance left over top speed, so they
    differ. The episodes and their successes are the same either way."""
    fan = load_scenario("3v1-fan")  # 10 s from 825 m: no capture
    sc = fan.model_copy(update={"timing": fan.timing.model_copy(update={"max_time_s": 10.0})})
    lp = load_policy(checkpoint_bytes(sc, algo="maddpg", hidden=16), sc)
    flat = FlatActor(lp.actor)
    noise = torch.randn(4, flat.vector().numel(), generator=torch.Generator().manual_seed(0))
    flats = flat.vector() + 0.05 * noise
    const = fly_candidates(flat, lp, sc, flats, 4, 3, 270.0)
    dist = fly_candidates(flat, lp, sc, flats, 4, 3, 270.0, fail_score="distance")
    assert torch.equal(const[1], dist[1]) and not bool(const[1].any())
    assert torch.equal(const[0], torch.full((4,), 270.0))
    # Each failure pays its distance left, at most the arena's diameter per evader.
    extra = (dist[0] - 270.0) * sc.pursuer.v_max_m_s
    assert bool((extra > 0).all()) and bool((extra < 2 * sc.arena.radius_m).all())
    assert len(set(dist[0].tolist())) == 4
    with pytest.raises(ValidationError, match="fail_score"):
        ESConfig(init="x", generations=1, fail_score="closest")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="fail_score 'closest'"):
        fly_candidates(flat, lp, sc, flats, 4, 3, 270.0, fail_score="closest")  # type: ignore[arg-type]


def test_the_shipping_bar_against_the_start() -> None:
    """At most one point of success and one second of capture time lost to generation 0."""
    start = (1.0, 51.3)
    assert _within_bar((0.99, 52.3), start)
    assert not _within_bar((0.985, 50.0), start)  # 1.5 points
    assert not _within_bar((1.0, 52.4), start)  # 1.1 s
    assert not _within_bar((0.5, math.nan), start)  # no capture where the start had some
    assert _within_bar((0.2, math.nan), (0.2, math.nan))  # no capture time to lose


def test_a_shipping_bar_run_keeps_only_probes_within_it(tmp_path: Path) -> None:
    rows = _finetune(tmp_path, tmp_path / "bar", toml="save_probes = true\nshipping_bar = true\n")
    assert rows
    best = read_checkpoint(tmp_path / "bar" / "best.safetensors").meta["evaluation"]
    assert best["within_shipping_bar"] is True
    probes = sorted((tmp_path / "bar").glob("probe-g*.safetensors"))
    flags = [read_checkpoint(p).meta["evaluation"]["within_shipping_bar"] for p in probes]
    assert flags[0] is True  # generation 0 is the bar itself
    sc = load_scenario("3v1-fan")
    init = tmp_path / "init.safetensors"
    conf = tmp_path / "zig.toml"
    conf.write_text("shipping_bar = true\n[evaders]\nzigzag = 1.0\n")
    args = ["finetune", "--scenario", str(_close_fan(tmp_path)), "--init", str(init)]
    args += ["--out", str(tmp_path / "zig"), "--generations", "1", "--config", str(conf)]
    assert sc.evader.strategy == "threat"
    result = runner.invoke(app, [*args, "--quiet"])
    assert result.exit_code != 0 and "leaves out" in result.output, result.output
