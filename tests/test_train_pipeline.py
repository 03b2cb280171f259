"""The training pipeline's graph (scripts/train_policies.mk) and its pick of a seed.

The graph is read with ``make -n`` (what would run, in an order -j1 would take): every
stage once, after what it reads, with the shipped recipe's budgets; ``SMOKE=1`` the same
commands with tiny budgets. The whole graph flown with SMOKE=1 takes minutes (see the
script's header), too long for this suite.
"""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from policy.checkpoint import read_checkpoint, write_checkpoint

ROOT = Path(__file__).resolve().parent.parent
STAGES = [
    *(f"{a}-3v1-fan{s}" for a in ("brnn", "maddpg") for s in ("", "-s1", "-stage2", "-es")),
    "brnn-3v1-fan-evaders",
    "brnn-3v1-fan-evaders2",
    *(f"{a}-{s}" for a in ("brnn", "maddpg") for s in ("3v1-triangle", "3v1-triangle-es")),
    *(f"{a}-{s}" for a in ("brnn", "maddpg") for s in ("5v2-dagger", "5v2-es")),
    *(f"{a}-{s}-memory" for a in ("brnn", "maddpg") for s in ("5v2", "3v1-triangle")),
    *(f"{a}-{s}-distill" for a in ("brnn", "maddpg") for s in ("5v2", "3v1-triangle")),
]
#: What each stage reads: the stages before it.
NEEDS = {
    "-3v1-fan-stage2": ("-3v1-fan", "-3v1-fan-s1"),
    "-3v1-fan-es": ("-3v1-fan-stage2",),
    "-3v1-triangle-es": ("-3v1-triangle",),
    "-3v1-triangle-memory": ("-3v1-triangle-es",),
    "-5v2-es": ("-5v2-dagger",),
    "-5v2-memory": ("-5v2-es",),
    "-5v2-distill": ("-5v2-memory",),
    "-3v1-triangle-distill": ("-3v1-triangle-memory",),
}

pytestmark = pytest.mark.skipif(shutil.which("make") is None, reason="needs make")


def _dry(tmp_path: Path, *extra: str) -> list[str]:
    out = subprocess.run(
        ["make", "-n", "-f", "scripts/train_policies.mk", f"RUNS={tmp_path}", *extra],
        cwd=ROOT,
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    return [line for line in out.splitlines() if "swarmctl " in line]


def _stage(line: str) -> str:
    m = re.search(r"--out \S+/([\w.-]+)", line)
    assert m is not None, line
    return m.group(1)


def test_every_stage_runs_once_after_what_it_reads(tmp_path: Path) -> None:
    order = [_stage(line) for line in _dry(tmp_path)]
    assert sorted(order) == sorted(STAGES)
    for stage in order:
        algo, rest = stage.split("-", 1)
        for needs in NEEDS.get(f"-{rest}", ()):
            assert order.index(f"{algo}{needs}") < order.index(stage), (stage, needs)
    assert order.index("brnn-3v1-fan-es") < order.index("brnn-3v1-fan-evaders")
    assert order.index("brnn-3v1-fan-evaders") < order.index("brnn-3v1-fan-evaders2")
    # The longest chain (BRNN on 3v1-fan) is started first.
    assert order[:2] == ["brnn-3v1-fan", "brnn-3v1-fan-s1"]


def test_the_two_lanes_share_no_stage_and_hold_them_all(tmp_path: Path) -> None:
    """train_policies.sh runs lane a and lane b, one `make` each: every stage in exactly
    one of them, each after what it reads, the longest chain (BRNN on 3v1-fan) first in
    lane a."""
    lanes = {k: [_stage(line) for line in _dry(tmp_path, f"lane-{k}")] for k in "ab"}
    assert not set(lanes["a"]) & set(lanes["b"])
    assert sorted(lanes["a"] + lanes["b"]) == sorted(STAGES)
    assert lanes["a"][:6] == [
        "brnn-3v1-fan",
        "brnn-3v1-fan-s1",
        "brnn-3v1-fan-stage2",
        "brnn-3v1-fan-es",
        "brnn-3v1-fan-evaders",
        "brnn-3v1-fan-evaders2",
    ]
    for order in lanes.values():
        for stage in order:
            algo, rest = stage.split("-", 1)
            for needs in NEEDS.get(f"-{rest}", ()):
                assert order.index(f"{algo}{needs}") < order.index(stage), (stage, needs)


@pytest.mark.parametrize("smoke", ["", "SMOKE=1"])
def test_the_configs_are_written_first_and_alone(tmp_path: Path, smoke: str) -> None:
    """``make configs`` (train_policies.sh runs it before the graph: with -j2, make gave the
    job slots to MADDPG's stage 1 while a config every chain reads was being written)
    writes every stage's config and starts no stage; the graph then has nothing of it
    left to write."""
    runs = tmp_path / "runs"
    args = ["make", "-s", "-f", "scripts/train_policies.mk", f"RUNS={runs}"]
    args += [smoke] if smoke else []
    subprocess.run([*args, "configs"], cwd=ROOT, check=True, capture_output=True)
    written = {p.name for p in runs.glob("*.toml")}
    want = {"fan_stage1.toml", "strong_bc.toml", "fan_stage2.toml", "dagger.toml"}
    assert written == want | ({"es_smoke.toml"} if smoke else set())
    assert not [p for p in runs.iterdir() if p.is_dir()]  # no stage ran
    rest = subprocess.run([*args[:1], "-n", *args[2:]], cwd=ROOT, capture_output=True, text=True)
    assert "printf" not in rest.stdout and "swarmctl train" in rest.stdout


def test_the_recipe_and_the_smoke_budgets(tmp_path: Path) -> None:
    full = {_stage(line): line for line in _dry(tmp_path / "full")}
    assert "--generations 108 --population 32 --episodes 64 --sigma 0.01" in full["brnn-3v1-fan-es"]
    assert "--generations 60 --population 32 --episodes 32 --sigma 0.02" in full["maddpg-5v2-es"]
    assert "--episodes 1100 --seed 1" in full["maddpg-3v1-fan-s1"]
    assert "--gamma 0.99" in full["brnn-3v1-fan-stage2"]
    assert "--generations 20 --seed 22" in full["brnn-3v1-fan-evaders2"]
    memory = full["brnn-5v2-memory"]
    assert "--init " + str(tmp_path / "full" / "brnn-5v2-es" / "best.safetensors") in memory
    assert "brnn-5v2-memory-es.toml --generations 72 --seed 42" in memory
    assert "--population 16 --episodes 16" in memory
    tri = full["brnn-3v1-triangle-memory"]
    assert "brnn-3v1-triangle-memory-es.toml --generations 219 --seed 44 --sigma 0.01" in tri
    distill = full["brnn-5v2-distill"]
    assert "--init " + str(tmp_path / "full" / "brnn-5v2-memory" / "best.safetensors") in distill
    assert "--config docs/training/brnn-5v2-distill.toml --seed 0" in distill
    # The same recipe for both algorithms: MADDPG's later stages are the BRNN's commands.
    assert "brnn-3v1-triangle-distill.toml --seed 0" in full["brnn-3v1-triangle-distill"]
    for stage in ("5v2-memory", "3v1-triangle-memory", "5v2-distill", "3v1-triangle-distill"):
        assert full[f"maddpg-{stage}"] == full[f"brnn-{stage}"].replace("brnn-", "maddpg-").replace(
            "docs/training/maddpg-", "docs/training/brnn-"
        )
    assert "--config" not in full["brnn-3v1-fan-es"]  # no smoke config in the recipe
    smoke = {_stage(line): line for line in _dry(tmp_path / "smoke", "SMOKE=1")}
    assert smoke.keys() == full.keys()
    assert "--generations 1 --population 2 --episodes 2" in smoke["brnn-3v1-fan-es"]
    assert "--episodes 4 --seed 1" in smoke["maddpg-3v1-fan-s1"]
    assert "--rounds 1 --envs 2 --updates 3 --probe-episodes 2" in smoke["brnn-5v2-distill"]


def test_the_pick_is_the_run_whose_best_probe_succeeded_most(tmp_path: Path) -> None:
    shipped = read_checkpoint(ROOT / "policy" / "checkpoints" / "brnn-3v1-fan.safetensors")
    for run, success in (("a", 0.90), ("b", 0.95), ("c", 0.95)):
        meta = {**shipped.meta, "evaluation": {"probe_success": success}}
        write_checkpoint(tmp_path / run / "best.safetensors", shipped.tensors, meta)
    runs = [str(tmp_path / r) for r in ("a", "b", "c")]
    pick = ROOT / "scripts" / "pick_run.py"
    out = subprocess.run([sys.executable, pick, *runs], capture_output=True, text=True)
    assert (out.returncode, out.stdout.strip()) == (0, runs[1])  # a tie goes to the first
    none = subprocess.run([sys.executable, pick], capture_output=True, text=True)
    assert none.returncode == 2 and "usage" in none.stderr
