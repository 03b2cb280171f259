"""``scripts/robustness.py --policy``: one policy's rows re-flown beside the saved others
(the rows of a policy do not depend on which others were flown with it)."""

from __future__ import annotations

import importlib.util
import json
import re
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture
def robustness(tmp_path: Path, monkeypatch: pytest.MonkeyPatch):  # type: ignore[no-untyped-def]
    spec = importlib.util.spec_from_file_location("robustness", ROOT / "scripts" / "robustness.py")
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    monkeypatch.setitem(sys.modules, "robustness", mod)  # the pool's workers pickle by name
    spec.loader.exec_module(mod)
    monkeypatch.setattr(mod, "PARTS", tmp_path)
    # The transfer variants cut to 6 s episodes (what is tested is the bookkeeping).
    variants = tmp_path / "variants"
    variants.mkdir()
    for v, _src in mod.TRANSFER:
        text = (mod.VARIANTS / f"{v}.toml").read_text()
        short = re.sub(r"(?m)^max_time_s = .*$", "max_time_s = 6.0", text)
        assert short != text
        (variants / f"{v}.toml").write_text(short)
    monkeypatch.setattr(mod, "VARIANTS", variants)
    return mod


def test_one_policy_is_reflown_beside_the_saved_rows(robustness, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    robustness.fly(["transfer"], 3, 5, 1)
    path = tmp_path / "transfer.json"
    first = json.loads(path.read_text())
    assert {r["policy"] for r in first["rows"]} == {
        "heuristic",
        "intercept",
        "brnn (3v1-fan)",
        "brnn (5v2)",
    }
    # Mark the saved intercept rows: a --policy heuristic run must keep them as they are.
    for r in first["rows"]:
        if r["policy"] == "intercept":
            r["success_rate"] = -1.0
    path.write_text(json.dumps(first))
    robustness.fly(["transfer"], 3, 5, 1, policies=("heuristic", "brnn"))
    again = json.loads(path.read_text())
    inter = [r for r in again["rows"] if r["policy"] == "intercept"]
    heur = [r for r in again["rows"] if r["policy"] == "heuristic"]
    assert len(inter) == len(heur) == 3 and all(r["success_rate"] == -1.0 for r in inter)
    # The re-flown rows are the first run's (same seed, same episodes).
    old_heur = {
        r["scenario"]: r["success_rate"] for r in first["rows"] if r["policy"] == "heuristic"
    }
    assert {r["scenario"]: r["success_rate"] for r in heur} == old_heur
    brnn = [r for r in again["rows"] if r["policy"].startswith("brnn")]
    assert [r["policy"] for r in brnn] == ["brnn (3v1-fan)", "brnn (5v2)", "brnn (5v2)"]
    assert again["complete"]
    # A whole part records its worker time; one re-flown in part none (the kept rows'
    # share is not known: it used to add the whole old figure to the new one).
    assert first["cpu_s"] > 0 and again["cpu_s"] is None
    assert "no worker time is recorded" in robustness.render()
    # Re-flying some rows needs saved figures of the same episodes and seed.
    with pytest.raises(SystemExit, match="4 episodes and seed 5"):
        robustness.fly(["transfer"], 4, 5, 1, policies=("heuristic",))
    with pytest.raises(SystemExit, match="3v1-fan"):
        robustness.fly(["3v1-fan"], 3, 5, 1, policies=("heuristic",))


def test_a_part_is_complete_only_with_every_policy_in_every_cell(
    robustness, tmp_path: Path
) -> None:  # type: ignore[no-untyped-def]
    robustness.CELLS = robustness.CELLS[:2]  # point mass: threat, straight
    robustness.ORDER = tuple(i for i in robustness.ORDER if i < 2)
    robustness.fly(["3v1-fan"], 3, 5, 1)
    path = tmp_path / "3v1-fan.json"
    saved = json.loads(path.read_text())
    assert saved["complete"] and len(saved["rows"]) == 2 * len(robustness.POLICIES)
    # A part whose BRNN never flew one cell stays incomplete when another policy's rows
    # are re-flown, though every cell then has rows.
    saved["rows"] = [r for r in saved["rows"] if not (r["cell"] == 1 and r["policy"] == "brnn")]
    path.write_text(json.dumps(saved))
    robustness.fly(["3v1-fan"], 3, 5, 1, policies=("heuristic",))
    again = json.loads(path.read_text())
    assert {r["cell"] for r in again["rows"]} == {0, 1}
    assert not again["complete"]


def test_the_drag_compensated_row_is_the_multirotor_columns_only(
    robustness, tmp_path: Path
) -> None:  # type: ignore[no-untyped-def]
    """brnn+drag-ff flies where there is drag (the multirotor) and nowhere else, and is
    rendered as a row of its own under the four policies."""
    threat = [i for i, c in enumerate(robustness.CELLS) if c[1] == "threat" and c[3] is None]
    robustness.ORDER = tuple(threat)  # threat on the point mass, randomized, multirotor
    load = robustness.load_scenario

    def short(name: str):  # type: ignore[no-untyped-def]
        sc = load(name)  # 6 s episodes: what is tested is which rows fly where
        return sc.model_copy(update={"timing": sc.timing.model_copy(update={"max_time_s": 6.0})})

    robustness.load_scenario = short
    robustness.fly(["3v1-fan"], 2, 5, 1)
    saved = json.loads((tmp_path / "3v1-fan.json").read_text())
    by_cell = {
        robustness.CELLS[i][2]: {r["policy"] for r in saved["rows"] if r["cell"] == i}
        for i in threat
    }
    assert by_cell["multirotor"] == {*robustness.POLICIES, "brnn+drag-ff"}
    assert by_cell["pointmass"] == by_cell["randomized"] == set(robustness.POLICIES)
    page = robustness.render()
    multirotor = page.split("### 3v1-fan, multirotor dynamics", 1)[1].split("###", 1)[0]
    assert "| brnn+drag-ff | " in multirotor
    assert page.count("| brnn+drag-ff | ") == 1


def test_one_kind_of_column_is_reflown_beside_the_saved_others(robustness, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    """--column team-loss re-flies the team-loss columns of every dynamics and keeps the
    other columns' saved figures as they are."""
    kinds = {robustness.column_kind(i) for i in range(len(robustness.CELLS))}
    assert kinds == {"threat", "straight", "hover", "zigzag", "team-loss"}
    keep = [
        i
        for i, c in enumerate(robustness.CELLS)
        if c[2] != "multirotor" and robustness.column_kind(i) in ("threat", "team-loss")
    ]
    robustness.ORDER = tuple(i for i in robustness.ORDER if i in keep)
    load = robustness.load_scenario

    def short(name: str):  # type: ignore[no-untyped-def]
        sc = load(name)  # 12 s episodes, a loss at 10 s: what is tested is which cells fly
        return sc.model_copy(update={"timing": sc.timing.model_copy(update={"max_time_s": 12.0})})

    robustness.load_scenario = short
    robustness.fly(["3v1-fan"], 2, 5, 1)
    path = tmp_path / "3v1-fan.json"
    first = json.loads(path.read_text())
    for r in first["rows"]:
        r["success_rate"] = -1.0  # marks: a re-flown cell loses its mark
    path.write_text(json.dumps(first))
    robustness.fly(["3v1-fan"], 2, 5, 1, policies=("brnn",), column="team-loss")
    again = json.loads(path.read_text())
    for r in again["rows"]:
        reflown = robustness.column_kind(r["cell"]) == "team-loss" and r["policy"] == "brnn"
        assert (r["success_rate"] != -1.0) == reflown, r
    assert len(again["rows"]) == len(first["rows"])
