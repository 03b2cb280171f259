"""scripts/check_results.py: every saved table flew the checkpoints shipped now.

A row of a learned policy records its checkpoint's sha256 (``policy.evaluate``); the
script compares the saved rows with the shipped files, flying nothing. The last test is
the repository's own: a checkpoint shipped without re-flying the tables fails it.
"""

from __future__ import annotations

import json
import re
import shutil
import subprocess
from pathlib import Path

import pytest
import torch
from conftest import load_script

from policy.evader_net import resolve_evader
from policy.evaluate import evaluate
from policy.registry import resolve_policy
from swarmcore import load_scenario
from swarmcore.evader import with_evader

check_results = load_script("check_results")
CHECKPOINTS = Path(__file__).resolve().parent.parent / "policy" / "checkpoints"

torch.set_num_threads(1)


def _fly(scenario: str, learned_evader: bool = False) -> list[dict[str, object]]:
    sc = load_scenario(scenario)
    if learned_evader:
        sc = with_evader(sc, "learned")
    pols = [resolve_policy(p, sc) for p in ("heuristic", "brnn")]
    ev = resolve_evader(None, sc) if learned_evader else None
    return [r.to_json() for r in evaluate(sc, pols, episodes=4, seed=0, evader=ev)]


def _table(tmp: Path, rows: list[dict[str, object]], scenario: str = "3v1-triangle") -> Path:
    rec = {"scenario": scenario, "episodes": 4, "seed": 0, "rows": rows}
    (tmp / f"{scenario}.json").write_text(json.dumps(rec), encoding="utf-8")
    return tmp


def test_a_row_records_the_checkpoint_it_flew(tmp_path: Path) -> None:
    rows = _fly("3v1-triangle")
    heuristic, brnn = rows
    assert heuristic["checkpoint_sha256"] is None and brnn["evader_sha256"] is None
    shipped = check_results.sha256(CHECKPOINTS / "brnn-3v1-triangle.safetensors")
    assert brnn["checkpoint_sha256"] == shipped
    assert check_results.check(_table(tmp_path, rows)) == []


def test_a_row_of_another_checkpoint_or_none_is_stale(tmp_path: Path) -> None:
    heuristic, brnn = _fly("3v1-triangle")
    other = {**brnn, "checkpoint_sha256": "0" * 64}
    (line,) = check_results.check(_table(tmp_path, [heuristic, other]))
    assert "tables 3v1-triangle, brnn: 1 row(s) stale" in line
    assert "flown with checkpoint 000000000000" in line
    assert "scripts/make_results.py --scenario 3v1-triangle" in line
    unrecorded = {k: v for k, v in brnn.items() if k != "checkpoint_sha256"}
    (line,) = check_results.check(_table(tmp_path, [unrecorded]))
    assert "records no checkpoint" in line
    # The same row checked against a folder where no 3v1-triangle BRNN is shipped.
    ckpts = tmp_path / "ckpts"
    ckpts.mkdir()
    shutil.copy(CHECKPOINTS / "brnn-5v2.safetensors", ckpts)
    (line,) = check_results.check(_table(tmp_path, [brnn]), ckpts)
    assert "none is shipped" in line


def test_the_parts_and_their_sources(tmp_path: Path) -> None:
    """A transfer row flew its source's BRNN; a learned-evader row the shipped evader."""
    _heuristic, brnn = _fly("3v1-fan", learned_evader=True)
    assert brnn["evader_sha256"] == check_results.sha256(CHECKPOINTS / "evader-3v1-fan.safetensors")
    part = {"scenario": "3v1-fan", "rows": {"brnn": {"learned": brnn}}}
    (tmp_path / "learned-evader").mkdir()
    (tmp_path / "learned-evader" / "3v1-fan.json").write_text(json.dumps(part), "utf-8")
    assert check_results.check(tmp_path) == []
    part["rows"]["brnn"]["learned"] = {**brnn, "evader_sha256": "f" * 64}  # type: ignore[index]
    (tmp_path / "learned-evader" / "3v1-fan.json").write_text(json.dumps(part), "utf-8")
    (line,) = check_results.check(tmp_path)
    assert "flown against evader ffffffffffff" in line
    shutil.rmtree(tmp_path / "learned-evader")
    transfer = {**brnn, "policy": "brnn (3v1-fan)", "scenario": "4v1-fan", "evader": "threat"}
    rec = {"part": "transfer", "rows": [transfer]}
    (tmp_path / "robustness").mkdir()
    (tmp_path / "robustness" / "transfer.json").write_text(json.dumps(rec), "utf-8")
    assert check_results.check(tmp_path) == []
    assert check_results.algo_of({"policy": "brnn+drag-ff"}) == "brnn"
    assert check_results.algo_of({"policy": "intercept"}) is None


def test_every_saved_table_flew_the_shipped_checkpoints() -> None:
    """RESULTS.md's parts are the checkpoints shipped now (re-fly what this names)."""
    assert check_results.main([]) == 0, "\n".join(check_results.check())


@pytest.mark.skipif(shutil.which("make") is None, reason="needs make")
def test_make_results_flies_every_section_then_checks() -> None:
    """Every script that writes a part of RESULTS.md is in `make results`, the check last."""
    root = Path(__file__).resolve().parent.parent
    out = subprocess.run(
        ["make", "-n", "results"], cwd=root, capture_output=True, text=True, check=True
    ).stdout
    ran = [ln.split()[1] for ln in out.splitlines() if ln.startswith(".venv/bin/python scripts/")]
    writers = {
        "scripts/make_results.py",
        "scripts/robustness.py",
        "scripts/team_loss_results.py",
        "scripts/reach_bound.py",
        "scripts/learned_evader_results.py",
    }
    assert writers <= set(ran), writers - set(ran)
    assert ran[-1] == "scripts/check_results.py"
    # Every section make_results.py puts in (each named beside the script that writes it).
    assembled = (root / "scripts" / "make_results.py").read_text(encoding="utf-8")
    sections = re.findall(r'SECTIONS / "[\w-]+\.md"  # (scripts/\w+\.py)', assembled)
    assert len(sections) >= 4 and set(sections) <= set(ran), sections
