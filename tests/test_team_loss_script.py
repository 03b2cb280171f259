"""``scripts/team_loss_results.py``: the smaller team and the table's reading."""

from __future__ import annotations

from types import ModuleType
from typing import Any

import pytest
from conftest import load_script

from swarmcore import load_scenario


@pytest.fixture(scope="module")
def script() -> ModuleType:
    return load_script("team_loss_results")


def test_the_smaller_team_is_one_pursuer_less_and_nothing_else(script: ModuleType) -> None:
    base = load_scenario("5v2")
    small = script.smaller_team(base)
    assert (small.name, small.n_pursuers, small.n_evaders) == ("4v2", 4, 2)
    a, b = base.model_dump(), small.model_dump()
    for d in (a, b):
        d.pop("name"), d["teams"].pop("pursuers")
    assert a == b
    assert script.smaller_team(load_scenario("3v1-triangle")).name == "2v1-triangle"
    # 2v1-fan still captures (two pursuers at once); one pursuer fewer cannot, and says so.
    two = script.smaller_team(load_scenario("3v1-fan"))
    with pytest.raises(ValueError, match=r"capture\.count"):
        script.smaller_team(two)


def test_maddpg_is_left_out_of_the_smaller_team_only(script: ModuleType) -> None:
    base = load_scenario("5v2")
    names = [p.name for p in script._policies(base, "5v2")]
    assert names == ["heuristic", "intercept", "maddpg", "brnn"]
    small = [p.name for p in script._policies(script.smaller_team(base), "5v2")]
    assert small == ["heuristic", "intercept", "brnn"]


def _row(policy: str, success: float) -> dict[str, Any]:
    return {
        "policy": policy,
        "success_rate": success,
        "success_ci95": [max(success - 0.05, 0.0), min(success + 0.05, 1.0)],
        "capture_time_s_mean": 60.0 if success else None,
    }


def test_the_table_reads_the_hole_against_the_even_deployment(script: ModuleType) -> None:
    cols = {f"{s:g}": [_row("maddpg", 0.3), _row("brnn", 0.4)] for s in script.LOSS_AT_S}
    cols[script.SMALLER] = [_row("brnn", 0.9)]
    part = {"scenario": "5v2", "smaller": "4v2", "episodes": 10, "seed": 0, "wall_s": 1.0}
    text = "\n".join(script.scenario_table({**part, "columns": cols}))
    assert "| maddpg | 30.0 %" in text and "cannot fly it (fixed team size) |" in text
    assert "90.0 % with 4v2 from an even deployment, 40.0 %" in text
    assert "one lost from 0 s" in text and "one lost from 50 s" in text
