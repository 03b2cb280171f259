"""Training and fine-tuning with domain randomisation and pursuer dropout."""

from __future__ import annotations

from pathlib import Path

import torch
from policy_bytes import checkpoint_bytes
from typer.testing import CliRunner

from policy.checkpoint import read_checkpoint
from policy.env import PursuitEnv
from swarmcore import load_scenario
from swarmcore.randomization import RandomizationConfig
from swarmcore.team_loss import TeamDropout
from swarmctl.cli import app

torch.set_num_threads(1)
runner = CliRunner()

BLOCKS = """
[randomization]
latency_s = [0.1, 0.2]
thrust_scale = [0.8, 1.2]

[dropout]
prob = 1.0
max_count = 1
at_s = [0.5, 1.5]
"""


def _short(tmp: Path) -> Path:
    sc = load_scenario("3v1-fan")
    short = sc.model_copy(update={"timing": sc.timing.model_copy(update={"max_time_s": 3.0})})
    path = tmp / "short.toml"
    path.write_text(short.to_toml())
    return path


def test_env_observes_the_randomized_world_and_drops_pursuers() -> None:
    sc = load_scenario("5v2")
    env = PursuitEnv(
        sc,
        8,
        seed=0,
        randomization=RandomizationConfig(obs_pos_sigma_m=(5.0, 5.0)),
        team_loss=TeamDropout(prob=1.0, max_count=1, at_s=(0.0, 0.0)),
    )
    assert (~env.world.p_active).sum(1).eq(1).all()
    lost = ~env.world.p_active
    assert env.obs[lost].abs().sum() == 0, "a lost pursuer's own row is zeros"
    tr = env.step(torch.zeros(8, sc.n_pursuers, 3))
    assert not tr.mask[lost].any()
    x_obs = tr.next_obs[..., 0][~lost]
    x_true = (env.world.p_pos[..., 0] / env.spec.pos_scale_m)[~lost]
    assert not torch.allclose(x_obs, x_true), "the policy reads the noisy observation"


def test_train_config_blocks_run_and_are_recorded(tmp_path: Path) -> None:
    cfg = tmp_path / "cfg.toml"
    cfg.write_text(
        "bc_env_steps = 20\nbc_updates = 5\ncritic_warmup_updates = 3\nprobe_episodes = 3\n"
        "batch_size = 16\n" + BLOCKS
    )
    out = tmp_path / "run"
    args = ["train", "--scenario", str(_short(tmp_path)), "--algo", "brnn", "--out", str(out)]
    args += ["--config", str(cfg), "--episodes", "6", "--n-envs", "3", "--hidden", "16"]
    r = runner.invoke(app, [*args, "--quiet"])
    assert r.exit_code == 0, r.output
    meta = read_checkpoint(out / "final.safetensors").meta["training"]["config"]
    assert meta["randomization"]["latency_s"] == [0.1, 0.2]
    assert meta["dropout"] == {"prob": 1.0, "max_count": 1, "at_s": [0.5, 1.5]}


def test_bad_blocks_are_refused_by_name(tmp_path: Path) -> None:
    base = ["train", "--scenario", "3v1-fan", "--algo", "brnn", "--out", str(tmp_path / "x")]
    for text, needle in (
        ("[randomization]\nlatncy_s = [0, 0.1]\n", "randomization.latncy_s"),
        ("[randomization]\nthrust_scale = [1.3, 0.9]\n", "thrust_scale: low (1.3) is above"),
        ("[dropout]\nprob = 2.0\n", "dropout.prob"),
        ("[dropout]\nmax_count = 3\n", "max_count of 3 leaves 0"),
    ):
        cfg = tmp_path / "bad.toml"
        cfg.write_text(text)
        r = runner.invoke(app, [*base, "--config", str(cfg), "--episodes", "1", "--quiet"])
        flat = " ".join(r.output.split())
        assert r.exit_code != 0 and needle in flat, r.output


def test_finetune_with_randomization_and_dropout(tmp_path: Path) -> None:
    sc = load_scenario("3v1-fan")
    init = tmp_path / "init.safetensors"
    init.write_bytes(checkpoint_bytes(sc, hidden=8))
    (tmp_path / "es.toml").write_text("probe_episodes = 4\nprobe_every = 2\n" + BLOCKS)
    out = tmp_path / "es"
    args = ["finetune", "--scenario", str(_short(tmp_path)), "--init", str(init)]
    args += ["--out", str(out), "--generations", "2", "--population", "4", "--episodes", "3"]
    r = runner.invoke(app, [*args, "--config", str(tmp_path / "es.toml"), "--quiet"])
    assert r.exit_code == 0, r.output
    meta = read_checkpoint(out / "final.safetensors").meta["training"]["config"]
    assert meta["dropout"]["prob"] == 1.0 and meta["randomization"]["thrust_scale"] == [0.8, 1.2]


def test_finetune_refuses_bad_blocks_by_name(tmp_path: Path) -> None:
    sc = load_scenario("5v2")
    init = tmp_path / "init.safetensors"
    init.write_bytes(checkpoint_bytes(sc, hidden=8))
    base = ["finetune", "--scenario", "5v2", "--init", str(init), "--out", str(tmp_path / "x")]
    for text, needle in (
        ("[randomization]\nyaw_lag = [1, 2]\n", "randomization.yaw_lag"),
        ("[randomization]\nlatency_s = [0.2, 0.1]\n", "latency_s: low (0.2) is above"),
        ("[dropout]\nmax_count = 4\n", "max_count of 4 leaves 1"),
        ("[dropout]\nat_s = [5.0, 1.0]\n", "dropout: Value error, at_s: [5.0, 1.0]"),
        ("[dropout]\nprob = -0.5\n", "dropout.prob"),
    ):
        cfg = tmp_path / "bad.toml"
        cfg.write_text(text)
        r = runner.invoke(app, [*base, "--config", str(cfg), "--generations", "1", "--quiet"])
        flat = " ".join(r.output.split())
        assert r.exit_code != 0 and needle in flat, r.output
        assert not (tmp_path / "x" / "final.safetensors").exists()
