"""Evaluation: Wilson intervals, same seeds for every policy, the eval command."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from policy.evaluate import evaluate, wilson_interval
from policy.heuristic import HeuristicPursuer
from swarmcore import load_scenario


def test_wilson_interval_known_values() -> None:
    lo, hi = wilson_interval(683, 1000)
    assert lo == pytest.approx(0.6537, abs=1e-3) and hi == pytest.approx(0.7109, abs=1e-3)
    assert wilson_interval(0, 10)[0] == pytest.approx(0.0, abs=1e-12)
    assert wilson_interval(10, 10)[1] == pytest.approx(1.0)


def test_same_policy_same_seed_same_figures() -> None:
    sc = load_scenario("3v1-triangle")
    a, b = evaluate(sc, [HeuristicPursuer(sc), HeuristicPursuer(sc)], episodes=32, seed=4)
    assert a.successes == b.successes and a.capture_times_s == b.capture_times_s
    (c,) = evaluate(sc, [HeuristicPursuer(sc)], episodes=32, seed=5)
    assert (c.successes, c.capture_times_s) != (a.successes, a.capture_times_s)
    assert a.paper_success == pytest.approx(0.768)


def test_eval_command_json() -> None:
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "swarmctl.cli",
            "eval",
            "--scenario",
            "3v1-fan",
            "--policy",
            "heuristic,intercept",
            "--episodes",
            "8",
            "--json",
        ],
        capture_output=True,
        text=True,
        check=True,
    )
    rows = [json.loads(line) for line in out.stdout.splitlines()]
    assert [r["policy"] for r in rows] == ["heuristic", "intercept"]
    for r in rows:
        assert {
            "scenario",
            "policy",
            "episodes",
            "success_rate",
            "success_ci95",
            "capture_time_s_mean",
        } <= r.keys()
        assert r["episodes"] == 8 and 0.0 <= r["success_rate"] <= 1.0


def test_eval_command_errors_are_clear() -> None:
    from typer.testing import CliRunner

    from swarmctl.cli import app

    # in this process (the command's own app): a refusal needs no interpreter start
    def refused(*argv: str) -> str:
        r = CliRunner().invoke(app, ["eval", *argv], env={"COLUMNS": "200"})
        assert r.exit_code == 2, r.output
        return " ".join(r.output.split())

    assert "no built-in scenario" in refused("--scenario", "nope", "--episodes", "2")
    assert "unknown policy" in refused("--scenario", "5v2", "--policy", "magic", "--episodes", "2")


def test_scenarios_command_lists_builtins() -> None:
    out = subprocess.run(
        [sys.executable, "-m", "swarmctl.cli", "scenarios", "--json"],
        capture_output=True,
        text=True,
        check=True,
    )
    names = [json.loads(line)["name"] for line in out.stdout.splitlines()]
    assert names == ["3v1-fan", "3v1-triangle", "5v2"]


def test_eval_table_names_the_checkpoints_it_flew() -> None:
    """A learned row's checkpoint, by the id the control plane gives it (its sha256)."""
    import hashlib

    from typer.testing import CliRunner

    from policy.learned import shipped_checkpoint
    from swarmctl.cli import app

    argv = ["eval", "-s", "3v1-triangle", "-p", "heuristic,brnn", "--episodes", "2"]
    r = CliRunner().invoke(app, argv, env={"COLUMNS": "200"})
    assert r.exit_code == 0, r.output
    path = shipped_checkpoint("brnn", "3v1-triangle")
    assert path is not None
    digest = hashlib.sha256(path.read_bytes()).hexdigest()
    caption = " ".join(r.output.split()[-5:])
    assert caption == f"checkpoints (sha256): 3v1-triangle brnn {digest[:12]}", r.output
