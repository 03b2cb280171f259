"""Training and evaluation spread over executors (``policy/executor.py``, ``--ray``).

The claim under test: cutting a generation's candidates, or an evaluation's episodes, into
tasks changes nothing, bit for bit, whether the tasks run in this process or on Ray
workers. The Ray tests start a real local runtime (loopback only) once for the module;
one test starts its own through the CLI, as a user's ``--ray`` does.
"""

from __future__ import annotations

import csv
import itertools
import json
import operator
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from policy_bytes import checkpoint_bytes
from typer.testing import CliRunner

from policy.candidates import FlatActor
from policy.es import _Flight, fly_population
from policy.evaluate import evaluate
from policy.executor import LocalExecutor, RayExecutor, content_key, split
from policy.heuristic import HeuristicPursuer, InterceptPursuer
from policy.learned import load_policy
from swarmcore import load_scenario
from swarmcore.randomization import RandomizationConfig
from swarmcore.team_loss import parse_team_loss
from swarmctl.cli import app
from swarmctl.commands._common import fill_optional_values

torch.set_num_threads(1)
runner = CliRunner()


class _Sliced(LocalExecutor):
    """This process, but cutting the work as ``workers`` Ray workers would."""

    def __init__(self, workers: int) -> None:
        self.workers = workers


def _close_fan(tmp: Path) -> Path:
    """3v1-fan with 4 s episodes from 60 m and a 50 m capture radius (scores differ)."""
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


def test_split_is_balanced_and_contiguous() -> None:
    assert split(33, 2) == [(0, 17), (17, 33)]
    assert split(5, 3) == [(0, 2), (2, 4), (4, 5)]
    assert split(2, 8) == [(0, 1), (1, 2)]
    for n in range(1, 40):
        for parts in range(1, 9):
            cut = split(n, parts)
            assert cut[0][0] == 0 and cut[-1][1] == n
            assert all(a[1] == b[0] for a, b in itertools.pairwise(cut))
            sizes = [b - a for a, b in cut]
            assert max(sizes) - min(sizes) <= 1 and min(sizes) >= 1
    with pytest.raises(ValueError):
        split(0, 2)


def test_optional_ray_value_is_filled() -> None:
    assert fill_optional_values(["eval", "--ray"]) == ["eval", "--ray", "local"]
    filled = fill_optional_values(["eval", "--ray", "-n", "3"])
    assert filled == ["eval", "--ray", "local", "-n", "3"]
    assert fill_optional_values(["eval", "--ray", "10.0.0.1:6379"]) == [
        "eval",
        "--ray",
        "10.0.0.1:6379",
    ]
    assert fill_optional_values(["eval", "--ray=auto"]) == ["eval", "--ray=auto"]


@pytest.mark.parametrize("episodes", [5, 24])
@pytest.mark.parametrize("algo", ["brnn", "maddpg"])
def test_slices_fly_like_the_whole_population(tmp_path: Path, algo: str, episodes: int) -> None:
    """Any cut of the candidates gives the same scores, bit for bit (odd episode counts
    included, where vectorised loops leave tails; with 24 episodes the actor computes only
    the running ones, as many as the slice's busiest candidate has: a different number of
    rows in every cut)."""
    sc = load_scenario(_close_fan(tmp_path))
    data = checkpoint_bytes(sc, algo=algo, hidden=8)
    lp = load_policy(data, sc)
    centre = FlatActor(lp.actor).vector()
    eps = torch.randn(4, centre.numel(), generator=torch.Generator().manual_seed(1))
    flats = torch.cat((centre[None], centre + 0.5 * eps, centre - 0.5 * eps))
    js = sc.model_dump_json()
    flight = _Flight(content_key(data, js), data, js, episodes, 6.0)
    whole = fly_population(LocalExecutor(), flight, flats, seed=11)
    assert whole[0].shape == (9,) and whole[0].unique().numel() > 1
    assert 0 < float(whole[1].min()) < 1 or episodes == 5  # some episodes end before others
    for workers in (2, 4, 9, 20):
        cut = fly_population(_Sliced(workers), flight, flats, seed=11)
        for got, want in zip(cut, whole, strict=True):
            assert torch.equal(got.nan_to_num(-1.0), want.nan_to_num(-1.0))


def _finetune(tmp: Path, out: Path, *extra: str) -> tuple[list[dict[str, str]], bytes]:
    sc = load_scenario("3v1-fan")
    init = tmp / "init.safetensors"
    if not init.exists():
        init.write_bytes(checkpoint_bytes(sc, hidden=8))
        (tmp / "es.toml").write_text("probe_episodes = 8\nprobe_every = 2\nsigma = 0.05\n")
    args = ["finetune", "--scenario", str(_close_fan(tmp)), "--init", str(init)]
    args += ["--out", str(out), "--generations", "3", "--population", "6", "--episodes", "5"]
    result = runner.invoke(app, [*args, "--config", str(tmp / "es.toml"), "--quiet", *extra])
    assert result.exit_code == 0, result.output
    rows = list(csv.DictReader((out / "metrics.csv").open()))
    for r in rows:
        r.pop("wall_s")
    return rows, (out / "final.safetensors").read_bytes()


def _weights(data: bytes) -> dict[str, torch.Tensor]:
    from policy.checkpoint import read_checkpoint

    return read_checkpoint(data).tensors


def _same_run(a: tuple[list[dict[str, str]], bytes], b: tuple[list[dict[str, str]], bytes]) -> None:
    assert a[0] == b[0]  # every generation's score, success, step norm and probe
    wa, wb = _weights(a[1]), _weights(b[1])
    assert wa.keys() == wb.keys()
    assert all(torch.equal(wa[k], wb[k]) for k in wa)


@pytest.fixture(scope="module")
def ray_runtime() -> RayExecutor:
    """One local Ray runtime of two workers for the module's in-process Ray tests."""
    pytest.importorskip("ray", reason="the cluster extra is not installed")
    ex = RayExecutor(workers=2)
    yield ex
    ex.close()


@pytest.mark.slow
def test_ray_finetune_is_the_single_process_run(tmp_path: Path, ray_runtime: RayExecutor) -> None:
    single = _finetune(tmp_path, tmp_path / "single")
    spread = _finetune(tmp_path, tmp_path / "ray", "--ray", "local", "--workers", "2")
    _same_run(single, spread)
    assert float(single[0][-1]["step_norm"]) > 0  # it moved


@pytest.mark.slow
def test_ray_eval_is_the_single_process_eval(tmp_path: Path, ray_runtime: RayExecutor) -> None:
    sc = load_scenario(_close_fan(tmp_path))
    data = checkpoint_bytes(sc, hidden=8)
    pols = [HeuristicPursuer(sc), InterceptPursuer(sc), load_policy(data, sc, name="tiny")]
    single = evaluate(sc, pols, episodes=21, seed=5, chunk=8)
    spread = evaluate(sc, pols, episodes=21, seed=5, chunk=8, executor=ray_runtime)
    for a, b in zip(single, spread, strict=True):
        assert a == b and a.capture_times_s == b.capture_times_s
    assert [r.episodes for r in single] == [21, 21, 21]
    # The world's options travel with the tasks (randomised dynamics, a pursuer lost).
    opts = {"randomization": RandomizationConfig(), "team_loss": parse_team_loss("1@1")}
    single = evaluate(sc, pols[:1], episodes=9, seed=2, chunk=4, **opts)
    spread = evaluate(sc, pols[:1], episodes=9, seed=2, chunk=4, executor=ray_runtime, **opts)
    assert single == spread and single[0].dynamics == "randomized"
    assert single != evaluate(sc, pols[:1], episodes=9, seed=2, chunk=4)


@pytest.mark.slow
def test_ray_task_error_is_the_workers_error(ray_runtime: RayExecutor) -> None:
    # A function the workers can import (this test module is not on their path).
    with pytest.raises(ZeroDivisionError):
        ray_runtime.map(operator.floordiv, 1, [1, 0, 2])
    seen: list[int] = []
    assert ray_runtime.map(operator.floordiv, 6, [1, 2, 3], on_done=seen.append) == [6, 3, 2]
    assert sorted(seen) == [0, 1, 2]


@pytest.mark.slow
def test_eval_cli_starts_its_own_ray_runtime(tmp_path: Path) -> None:
    """``eval --ray`` with no address, as a user types it: a local runtime of its own,
    quiet, the same JSON as without it."""
    pytest.importorskip("ray", reason="the cluster extra is not installed")
    fan = str(_close_fan(tmp_path))
    base = [sys.executable, "-m", "swarmctl.cli", "eval", "--scenario", fan, "--json"]
    base += ["--policy", "heuristic", "--episodes", "12", "--chunk", "5", "--seed", "2"]
    env = {**_env(), "RAY_ADDRESS": ""}
    single = subprocess.run(base, capture_output=True, text=True, env=env, timeout=600)
    spread = subprocess.run(
        [*base, "--ray", "--workers", "2"], capture_output=True, text=True, env=env, timeout=600
    )
    assert single.returncode == 0, single.stderr
    assert spread.returncode == 0, spread.stderr
    assert json.loads(spread.stdout) == json.loads(single.stdout)


def _env() -> dict[str, str]:
    import os

    root = str(Path(__file__).resolve().parents[1])
    return {**os.environ, "PYTHONPATH": root + os.pathsep + os.environ.get("PYTHONPATH", "")}


@pytest.mark.parametrize("command", ["eval", "finetune"])
def test_ray_flag_without_ray_says_how_to_install(tmp_path: Path, command: str) -> None:
    """With ray unimportable, ``--ray`` fails naming the extra to install."""
    init = tmp_path / "init.safetensors"
    init.write_bytes(checkpoint_bytes(load_scenario("3v1-fan"), hidden=8))
    args = {
        "eval": ["eval", "--scenario", "3v1-fan", "--policy", "heuristic", "--episodes", "2"],
        "finetune": [
            *("finetune", "--scenario", "3v1-fan", "--init", str(init)),
            *("--out", str(tmp_path / "o"), "--generations", "1"),
        ],
    }[command]
    code = (
        "import sys; sys.modules['ray'] = None; sys.argv = ['swarmctl', *sys.argv[1:]]; "
        "from swarmctl.cli import main; main()"
    )
    r = subprocess.run(
        [sys.executable, "-c", code, *args, "--ray"],
        capture_output=True,
        text=True,
        env=_env(),
        timeout=300,
    )
    assert r.returncode == 2, r.stderr
    assert "install it with: pip install 'swarmctl[cluster]'" in " ".join(r.stderr.split())
    assert not (tmp_path / "o" / "metrics.csv").exists()


def test_workers_without_ray_is_refused() -> None:
    r = runner.invoke(app, ["eval", "--scenario", "3v1-fan", "-n", "2", "--workers", "2"])
    assert r.exit_code == 2 and "--workers needs --ray" in r.output
    r = runner.invoke(app, ["eval", "--scenario", "3v1-fan", "-n", "2", "--chunk", "0"])
    assert r.exit_code == 2
