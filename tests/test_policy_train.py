"""Tiny-budget smoke runs of ``swarmctl train`` for both algorithms, resume included;
the training knobs (n-step returns, probe selection, time cost) and TensorBoard logging."""

from __future__ import annotations

import csv
import math
from pathlib import Path

import pytest
import torch
from pydantic import ValidationError
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
from typer.testing import CliRunner

from policy.checkpoint import read_checkpoint
from policy.ddpg import DDPGLearner, make_networks
from policy.env import Transition
from policy.learned import load_policy
from policy.replay import NStep, ReplayBuffer
from policy.reward import RewardConfig, compute_reward
from policy.train import TrainConfig, _probe_key
from swarmcore import load_scenario
from swarmcore.world import BatchedWorld
from swarmctl.cli import app

torch.set_num_threads(1)
runner = CliRunner()


# Small phases so a smoke run takes seconds; the code path is the real one.
SMALL = """
bc_env_steps = 20
bc_updates = 5
critic_warmup_updates = 3
probe_episodes = 3
batch_size = 16
"""


def _short_scenario(tmp: Path) -> Path:
    """3v1-fan with 3 s episodes, so a few episodes end within a smoke run."""
    sc = load_scenario("3v1-fan")
    short = sc.model_copy(update={"timing": sc.timing.model_copy(update={"max_time_s": 3.0})})
    path = tmp / "short.toml"
    path.write_text(short.to_toml())
    return path


def _train(out: Path, algo: str, *extra: str) -> None:
    cfg = out.parent / "small.toml"
    cfg.write_text(SMALL)
    args = [
        "train",
        "--scenario",
        str(_short_scenario(out.parent)),
        "--algo",
        algo,
        "--out",
        str(out),
        "--config",
        str(cfg),
        "--episodes",
        "6",
        "--n-envs",
        "3",
        "--hidden",
        "16",
        "--quiet",
        *extra,
    ]
    result = runner.invoke(app, args)
    assert result.exit_code == 0, result.output


@pytest.mark.parametrize("algo", ["brnn", "maddpg"])
def test_smoke_and_resume(tmp_path: Path, algo: str) -> None:
    out = tmp_path / algo
    _train(out, algo)
    for name in ("metrics.csv", "final.safetensors", "best.safetensors", "resume.safetensors"):
        assert (out / name).is_file(), name
    rows = list(csv.DictReader((out / "metrics.csv").open()))
    assert rows and {"episodes", "success_ma", "return_ma", "probe_success"} <= set(rows[0])
    pol = load_policy(out / "best.safetensors", load_scenario("3v1-fan"))
    assert pol.algo == algo
    # TensorBoard (installed with the dev extra): the CSV's scalars, one event per row.
    acc = EventAccumulator(str(out / "tensorboard"))
    acc.Reload()
    tags = set(acc.Tags()["scalars"])
    assert {"train/episodes", "train/updates", "train/noise", "train/wall_s"} <= tags
    events = acc.Scalars("train/updates")
    assert len(events) == len(rows)
    assert [e.step for e in events] == [int(r["env_steps"]) for r in rows]
    assert [e.value for e in events] == [float(r["updates"]) for r in rows]
    probes = [float(r["probe_success"]) for r in rows if r["probe_success"] != "nan"]
    assert [e.value for e in acc.Scalars("train/probe_success")] == pytest.approx(probes)

    # Without --resume an existing run is protected; with it the run goes on.
    again = runner.invoke(
        app,
        [
            "train",
            "--scenario",
            str(_short_scenario(tmp_path)),
            "--algo",
            algo,
            "--out",
            str(out),
            "--episodes",
            "3",
            "--quiet",
        ],
    )
    assert again.exit_code != 0 and "--resume" in again.output
    _train(out, algo, "--resume", "--episodes", "12")
    rows2 = list(csv.DictReader((out / "metrics.csv").open()))
    assert len(rows2) > len(rows)
    assert int(rows2[-1]["episodes"]) >= 12


def test_bad_options(tmp_path: Path) -> None:
    r = runner.invoke(
        app,
        [
            "train",
            "--scenario",
            "3v1-fan",
            "--algo",
            "ppo",
            "--out",
            str(tmp_path),
            "--episodes",
            "1",
        ],
    )
    assert r.exit_code == 2 and "brnn or maddpg" in r.output
    r = runner.invoke(app, ["train", "--scenario", "3v1-fan", "--out", str(tmp_path)])
    assert r.exit_code == 2 and "budget" in r.output


def _tr(reward: list[float], done: list[bool], terminal: list[bool], tag: float) -> Transition:
    """A one-step transition of 2 episodes, 1 agent; ``tag`` marks its observations."""
    b = len(reward)
    return Transition(
        obs=torch.full((b, 1, 2), tag),
        action=torch.zeros(b, 1, 3),
        reward=torch.tensor(reward).unsqueeze(1),
        next_obs=torch.full((b, 1, 2), tag + 0.5),
        terminal=torch.tensor(terminal),
        done=torch.tensor(done),
        mask=torch.ones(b, 1, dtype=torch.bool),
    )


def test_n_step_returns_stop_at_the_episode_end() -> None:
    g = 0.5
    acc = NStep(3, g)
    # Episode 0 runs on; episode 1 is captured at the second step (terminal) and restarts.
    steps = [
        _tr([1.0, 1.0], [False, False], [False, False], 0.0),
        _tr([2.0, 10.0], [False, True], [False, True], 1.0),
        _tr([4.0, 100.0], [False, False], [False, False], 2.0),
        _tr([8.0, 1000.0], [True, False], [False, False], 3.0),  # 0: time limit
    ]
    assert acc.push(steps[0]) is None and acc.push(steps[1]) is None
    first = acc.push(steps[2])
    assert first is not None
    assert first.reward[:, 0].tolist() == [1 + g * 2 + g * g * 4, 1 + g * 10]
    assert first.steps.tolist() == [3.0, 2.0]
    assert first.next_obs[:, 0, 0].tolist() == [2.5, 1.5]  # after the last summed step
    assert first.terminal.tolist() == [False, True]
    assert first.obs[:, 0, 0].tolist() == [0.0, 0.0]
    second = acc.push(steps[3])
    assert second is not None
    # Episode 0 truncated by the time limit: done, not terminal (it bootstraps).
    assert second.reward[:, 0].tolist() == [2 + g * 4 + g * g * 8, 10.0]
    assert second.steps.tolist() == [3.0, 1.0]
    assert second.done.tolist() == [True, True] and second.terminal.tolist() == [False, True]

    buf = ReplayBuffer(8, 1, 2)
    buf.add(first)
    buf.add(steps[0])  # a one-step transition: steps 1
    assert buf.steps[:4].tolist() == [3.0, 2.0, 1.0, 1.0]
    assert buf.not_terminal[:2].tolist() == [1.0, 0.0]

    one = NStep(1, g)
    assert one.push(steps[0]) is steps[0]  # n = 1 is today's one-step transition
    with pytest.raises(ValueError, match="n >= 1"):
        NStep(0, g)


def test_critic_target_bootstraps_with_gamma_to_the_steps() -> None:
    torch.manual_seed(0)
    actor, critic = make_networks("brnn", 1, 2, 8)
    lr = DDPGLearner(
        actor, critic, lr_actor=1e-3, lr_critic=0.0, gamma=0.5, tau=0.01, grad_clip=1.0
    )
    buf = ReplayBuffer(4, 1, 2)
    tr = _tr([1.0, 1.0], [False, False], [False, False], 0.3)
    buf.add(Transition(**{**tr.__dict__, "steps": torch.tensor([1.0, 3.0])}))
    b = buf.sample(64)
    with torch.no_grad():
        q_next = lr.critic_target(b.next_obs, lr.actor_target(b.next_obs))
        q = lr.critic(b.obs, b.action)
    expected = ((q - (b.reward + (0.5**b.steps).unsqueeze(1) * q_next)) ** 2).mean()
    assert set(b.steps.tolist()) == {1.0, 3.0}
    assert lr.update_critic(b) == pytest.approx(float(expected), rel=1e-5)


def test_probe_selection() -> None:
    # Default: the most successful probe, then the fastest.
    assert _probe_key(0.99, 50.0, None) > _probe_key(0.98, 40.0, None)
    assert _probe_key(0.99, 40.0, None) > _probe_key(0.99, 50.0, None)
    # With a floor: the fastest probe at or above it, then anything above the floor wins.
    assert _probe_key(0.96, 40.0, 0.95) > _probe_key(1.0, 46.0, 0.95)
    assert _probe_key(0.95, 46.0, 0.95) > _probe_key(0.94, 30.0, 0.95)
    assert _probe_key(0.94, 30.0, 0.95) > _probe_key(0.90, 30.0, 0.95)
    assert _probe_key(0.0, math.nan, 0.95) > _probe_key(-1.0, math.inf, 0.95)  # the start


def test_knobs_default_to_one_step_and_are_validated() -> None:
    cfg = TrainConfig(scenario="3v1-fan", algo="brnn", episodes=1)
    assert cfg.n_step == 1 and cfg.probe_min_success is None
    with pytest.raises(ValidationError, match="n_step"):
        TrainConfig(scenario="3v1-fan", algo="brnn", episodes=1, n_step=0)
    with pytest.raises(ValidationError, match="probe_min_success"):
        TrainConfig(scenario="3v1-fan", algo="brnn", episodes=1, probe_min_success=1.5)


def test_n_step_run_records_its_knobs(tmp_path: Path) -> None:
    (tmp_path / "knobs.toml").write_text(SMALL + "n_step = 4\nprobe_min_success = 0.5\n")
    out = tmp_path / "run"
    _train(out, "brnn", "--config", str(tmp_path / "knobs.toml"))
    cfg = read_checkpoint(out / "final.safetensors").meta["training"]["config"]
    assert cfg["n_step"] == 4 and cfg["probe_min_success"] == 0.5


def test_time_cost_is_per_second_and_per_active_pursuer() -> None:
    sc = load_scenario("3v1-fan")
    world = BatchedWorld(sc, 2, seed=0)
    world.p_active[1, 2] = False
    before = world.team_state()
    step = world.step(torch.zeros(2, 3, 3))
    after = world.team_state()
    base = compute_reward(before, after, step, sc, RewardConfig())
    cost = compute_reward(before, after, step, sc, RewardConfig(time_cost_per_s=0.5))
    expected = torch.full((2, 3), -0.5 * sc.timing.dt_s)
    expected[1, 2] = 0.0  # a lost pursuer gets nothing
    assert torch.allclose(cost - base, expected)
    with pytest.raises(ValidationError, match="time_cost_per_s"):
        RewardConfig(time_cost_per_s=-1.0)


def test_dagger_rounds_fly_the_clone_and_probe_each_round(tmp_path: Path) -> None:
    knobs = "dagger_rounds = 2\ndagger_env_steps = 7\ndagger_updates = 4\n"
    (tmp_path / "dagger.toml").write_text(SMALL + knobs)
    out = tmp_path / "run"
    _train(out, "brnn", "--config", str(tmp_path / "dagger.toml"))
    rows = list(csv.DictReader((out / "metrics.csv").open()))
    dagger = [r for r in rows if r["phase"] == "dagger"]
    assert dagger, "no DAgger rows in metrics.csv"
    # The demonstrations' 20 steps, then 7 flown by the clone in each of the two rounds.
    assert max(int(r["env_steps"]) for r in dagger) == 20 + 2 * 7
    # A row after each round, with that round's probe.
    assert len(dagger) >= 2 and all(r["probe_success"] != "nan" for r in dagger[-2:])
    cfg = read_checkpoint(out / "final.safetensors").meta["training"]["config"]
    assert cfg["dagger_rounds"] == 2 and cfg["dagger_env_steps"] == 7
    with pytest.raises(ValidationError, match="dagger_env_steps"):
        TrainConfig(scenario="3v1-fan", algo="brnn", episodes=1, dagger_env_steps=0)
