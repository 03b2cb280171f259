"""Scenarios: built-ins load, bad files are refused with file, field and problem named."""

from __future__ import annotations

from pathlib import Path

import pytest

from swarmcore import ScenarioError, builtin_scenarios, load_scenario
from swarmcore.scenario import Scenario

BUILTINS = ["3v1-fan", "3v1-triangle", "5v2"]


def test_builtins_are_listed() -> None:
    assert builtin_scenarios() == sorted(BUILTINS)


@pytest.mark.parametrize("name", BUILTINS)
def test_builtin_is_frozen_and_round_trips(name: str, tmp_path: Path) -> None:
    sc = load_scenario(name)
    assert sc.name == name and sc.version >= 1
    assert sc.paper["heuristic_success"] > 0.5
    copy = tmp_path / "mine.toml"
    copy.write_text(sc.to_toml())
    assert load_scenario(copy) == sc


def _write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "bad.toml"
    path.write_text(text)
    return path


def _variant(tmp_path: Path, old: str, new: str) -> Path:
    text = load_scenario("3v1-fan").to_toml()
    assert old in text
    return _write(tmp_path, text.replace(old, new, 1))


def test_unknown_key_is_named(tmp_path: Path) -> None:
    path = _variant(tmp_path, "[arena]\n", "[arena]\nradius_km = 3.0\n")
    with pytest.raises(ScenarioError) as info:
        load_scenario(path)
    assert str(path) in str(info.value)
    assert "arena.radius_km" in str(info.value)
    assert "unknown key" in str(info.value)


def test_out_of_range_value_is_named(tmp_path: Path) -> None:
    path = _variant(tmp_path, "v_max_m_s = 20.0", "v_max_m_s = -3.0")
    with pytest.raises(ScenarioError, match=r"pursuer\.v_max_m_s"):
        load_scenario(path)


def test_inconsistent_capture_rule_is_explained(tmp_path: Path) -> None:
    path = _variant(tmp_path, "count = 2", "count = 7")
    with pytest.raises(ScenarioError, match=r"exceeds teams\.pursuers"):
        load_scenario(path)


def test_not_toml_and_missing_file(tmp_path: Path) -> None:
    with pytest.raises(ScenarioError, match="not valid TOML"):
        load_scenario(_write(tmp_path, "name = [unclosed"))
    with pytest.raises(ScenarioError, match="cannot read"):
        load_scenario(tmp_path / "absent.toml")
    with pytest.raises(ScenarioError, match="no built-in scenario"):
        load_scenario("9v9")


def test_user_scenario_with_other_team_size(tmp_path: Path) -> None:
    text = load_scenario("5v2").to_toml().replace("pursuers = 5", "pursuers = 7")
    sc = Scenario.from_toml(text, source="7v2")
    assert sc.n_pursuers == 7
