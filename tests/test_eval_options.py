"""``swarmctl eval --evader / --dynamics / --team-loss`` and ``evaluate``'s world options."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from policy.evaluate import evaluate
from policy.heuristic import HeuristicPursuer
from swarmcore import load_scenario
from swarmcore.evader import with_evader
from swarmcore.randomization import RandomizationConfig
from swarmcore.team_loss import TeamLoss


def _eval(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "swarmctl.cli", "eval", "--episodes", "4", *args],
        capture_output=True,
        text=True,
    )


def _flat(text: str) -> str:
    return " ".join(text.split())


def test_options_change_the_world_and_are_reported() -> None:
    # 8 episodes of at most 60 s: a batch flies until its longest episode ends, so the
    # episodes' length is the cost (12 s of CPU here against 25 s for 24 of 120 s), and
    # every option still changes the seeded outcomes.
    sc = load_scenario("5v2")
    sc = sc.model_copy(update={"timing": sc.timing.model_copy(update={"max_time_s": 60.0})})
    pol = [HeuristicPursuer(sc)]
    (base,) = evaluate(sc, pol, episodes=8, seed=3)
    (rz,) = evaluate(sc, pol, episodes=8, seed=3, randomization=RandomizationConfig())
    (lost,) = evaluate(sc, pol, episodes=8, seed=3, team_loss=TeamLoss(count=3, at_s=0.0))
    (hov,) = evaluate(with_evader(sc, "hover"), pol, episodes=8, seed=3)
    assert (base.evader, base.dynamics, base.team_loss) == ("threat", "pointmass", None)
    assert (rz.dynamics, lost.team_loss, hov.evader) == ("randomized", "3@0", "hover")
    assert rz.capture_times_s != base.capture_times_s
    assert lost.successes < base.successes
    assert hov.capture_times_s != base.capture_times_s


def test_eval_command_flies_the_options() -> None:
    out = _eval(
        "--scenario",
        "3v1-fan",
        "--policy",
        "heuristic",
        "--evader",
        "straight",
        "--dynamics",
        "randomized",
        "--team-loss",
        "1@5",
        "--json",
    )
    assert out.returncode == 0, out.stderr
    (row,) = [json.loads(line) for line in out.stdout.splitlines()]
    assert (row["evader"], row["dynamics"], row["team_loss"]) == ("straight", "randomized", "1@5")


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (
            ("--evader", "ghost"),
            "--evader 'ghost': unknown evader; expected one of threat, straight, hover, zigzag",
        ),
        (
            ("--dynamics", "rigid"),
            "--dynamics 'rigid': unknown dynamics; expected one of pointmass, randomized",
        ),
        (("--team-loss", "one@10"), "--team-loss: team loss 'one@10': expected K@S"),
        (("--team-loss", "2@10"), "team loss of 2 leaves 1 of 3v1-fan's 3 pursuers"),
        (("--device", "tpu"), "--device 'tpu': expected cpu or cuda (cuda:N)"),
        (("--device", "meta"), "--device 'meta': expected cpu or cuda (cuda:N)"),
    ],
)
def test_eval_command_refuses_bad_options_by_name(args: tuple[str, ...], message: str) -> None:
    from typer.testing import CliRunner

    from swarmctl.cli import app

    # in this process (the command's own app): a refusal needs no interpreter start
    argv = ["eval", "--episodes", "4", "--scenario", "3v1-fan", "--policy", "heuristic", *args]
    r = CliRunner().invoke(app, argv, env={"COLUMNS": "200"})
    assert r.exit_code == 2 and message in _flat(r.output), r.output


@pytest.mark.skipif(
    __import__("torch").cuda.is_available(), reason="this machine has a CUDA device"
)
@pytest.mark.parametrize("command", ["eval", "train"])
def test_cuda_without_a_cuda_device_is_refused_before_any_work(command: str) -> None:
    """Not a traceback from the world's generator: what is missing, and which torch."""
    from typer.testing import CliRunner

    from swarmctl.cli import app

    rest = ["--policy", "heuristic", "--episodes", "4"] if command == "eval" else ["--out", "x"]
    argv = [command, "--scenario", "3v1-fan", *rest, "--device", "cuda"]
    r = CliRunner().invoke(app, argv, env={"COLUMNS": "200"})
    assert r.exit_code == 2, r.output
    assert "--device cuda: no CUDA device is available on this machine (torch" in _flat(r.output)
