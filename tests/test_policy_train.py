"""Tiny-budget smoke runs of ``swarmctl train`` for both algorithms, resume included."""

from __future__ import annotations

import csv
from pathlib import Path

import pytest
import torch
from typer.testing import CliRunner

from policy.learned import load_policy
from sitl_mock import load_scenario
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
