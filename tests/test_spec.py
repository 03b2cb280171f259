"""One engagement spec for every front end: engage's flags, swarmctl.toml and REST build
the same :class:`~swarmctl.spec.EngagementSpec`, with one validation and one set of
messages, each naming the key as its user wrote it."""

from __future__ import annotations

from pathlib import Path

import httpx
import pytest
from conftest import spec_of_engage

from swarmcore import load_scenario
from swarmctl.api.host import EngagementHost
from swarmctl.api.launchers import SpecLauncher
from swarmctl.api.models import StartEngagement
from swarmctl.api.plane import ControlPlane, ControlPlaneConfig
from swarmctl.config import load_config, toml_name
from swarmctl.hotswap import builtin_record
from swarmctl.spec import EngagementSpec, SpecError

AUTH = {"Authorization": "Bearer T"}


def _problems(data: dict, *, resolve: bool = False) -> dict[str, str]:
    with pytest.raises(SpecError) as info:
        spec = EngagementSpec.build(data)
        if resolve:
            spec.resolve()
    return dict(info.value.problems)


def test_defaults_fly_the_shipped_brnn_against_the_embedded_mock() -> None:
    plan = EngagementSpec().resolve()
    assert plan.embedded and plan.policy == "brnn" and plan.scenario.name == "5v2"
    assert plan.pursuer_ids == [1, 2, 3, 4, 5] and plan.target_ids == [101, 102]
    assert plan.faults is None and plan.signing_key is None


@pytest.mark.parametrize(
    ("data", "field", "words"),
    [
        ({"seed": -1}, "seed", "greater than or equal to 0"),
        ({"speedup": 0}, "speedup", "a number in (0, 1000] or \"max\""),
        ({"speedup": "fast"}, "speedup", "got 'fast'"),
        ({"scenerio": "5v2"}, "scenerio", "unknown key"),
        ({"vehicles": {"connect": ["serial:/dev/ttyS0"]}}, "vehicles.connect", "udpin:HOST"),
        ({"vehicles": {"pursuers": [1, 2]}}, "vehicles.pursuers", "mock numbers its own"),
        ({"vehicles": {"connect": ["udpin:127.0.0.1:0"], "grounded": True}},
         "vehicles.grounded", "real vehicles are where they are"),
        ({"vehicles": {"connect": ["udpin:127.0.0.1:0"], "adsb": True}},
         "vehicles.adsb", "ICAO addresses"),
        ({"vehicles": {"connect": ["udpin:127.0.0.1:0"]}, "speedup": "max"},
         "speedup", "max (lockstep) needs the embedded mock"),
        ({"vehicles": {"connect": ["udpin:127.0.0.1:0"]}, "faults": {"loss_pct": 5}},
         "faults.loss_pct", "injected by the embedded mock"),
        ({"safety": {"reaction_s": 50}}, "safety.reaction_s", "at most 5 s"),
        ({"faults": {"kill": ["2@soon"]}}, "faults.kill", "is not SYSID@SECONDS"),
    ],
)  # fmt: skip
def test_each_problem_names_its_field(data: dict, field: str, words: str) -> None:
    problems = _problems(data)
    assert field in problems and words in problems[field], problems


@pytest.mark.parametrize(
    ("data", "field", "words"),
    [
        ({"scenario": "nope"}, "scenario", "nope"),
        ({"scenario": "3v1-fan", "safety": {"fence_margin_m": 400}},
         "safety.fence_margin_m", "at most half the arena radius (650 m) = 325 m"),
        ({"scenario": "3v1-fan", "faults": {"kill": ["9@1"]}}, "faults.kill", "no such vehicle"),
        ({"scenario": "3v1-fan", "vehicles": {"connect": ["udpin:127.0.0.1:0"],
                                              "pursuers": [1, 2]}},
         "vehicles.pursuers", "flies 3 pursuers"),
        ({"vehicles": {"adsb_icao": [1]}}, "vehicles.adsb_icao", "flies 2 target(s)"),
        ({"vehicles": {"signing_key_file": "/nonexistent/key"}},
         "vehicles.signing_key_file", ""),
    ],
)  # fmt: skip
def test_checks_against_the_scenario_name_their_field(data: dict, field: str, words: str) -> None:
    problems = _problems(data, resolve=True)
    assert field in problems and words in problems[field], problems


def test_every_front_end_builds_the_same_spec(tmp_path: Path) -> None:
    """engage's flags, swarmctl.toml and a REST request over serve's defaults."""
    from swarmctl.commands import engage as engage_cmd

    from_flags = spec_of_engage(
        ["--scenario", "3v1-fan", "--seed", "4", "--separation-m", "12", "--loss", "5",
         "--takeoff", "--drag-ff", "--policy", "heuristic"]
    )  # fmt: skip
    assert engage_cmd.FLAGS["safety.min_separation_m"] == "--separation-m"

    path = tmp_path / "swarmctl.toml"
    path.write_text(
        '[engagement]\nscenario = "3v1-fan"\nseed = 4\npolicy = "heuristic"\n'
        "[vehicles]\ntakeoff = true\ndrag_ff = true\n[safety]\nmin_separation_m = 12.0\n"
        "[faults]\nloss_pct = 5.0\n"
    )
    from_toml = load_config(path).spec()

    req = StartEngagement.model_validate(
        {"scenario": "3v1-fan", "seed": 4, "policy": "heuristic",
         "vehicles": {"takeoff": True, "drag_ff": True},
         "safety": {"min_separation_m": 12}, "faults": {"loss_pct": 5}}
    )  # fmt: skip
    from_rest = SpecLauncher(EngagementSpec()).plan(req).spec

    def norm(s: EngagementSpec) -> dict:
        return s.model_dump()

    assert norm(from_flags) == norm(from_toml) == norm(from_rest)
    assert from_flags.vehicles.drag_ff is True


def test_toml_errors_name_the_file_key(tmp_path: Path) -> None:
    path = tmp_path / "swarmctl.toml"
    path.write_text('[vehicles]\nconnect = ["udpin:127.0.0.1:0"]\n[faults]\nkill = ["2@10"]\n')
    with pytest.raises(SpecError) as info:
        load_config(path).spec()
    assert "faults.kill: faults are injected" in info.value.render(toml_name)
    assert toml_name("seed") == "engagement.seed" and toml_name("") == "(top level)"


async def test_a_start_request_names_its_policy_and_cannot_change_the_links() -> None:
    sc = load_scenario("3v1-fan")
    host = EngagementHost(sc, launcher=SpecLauncher(EngagementSpec.build({"scenario": "3v1-fan"})))
    cfg = ControlPlaneConfig(api_port=0, token="T")
    async with (
        ControlPlane(host, builtin_record("heuristic", sc), cfg) as plane,
        httpx.AsyncClient(base_url=plane.url, timeout=60) as c,
    ):
        for body, code, words in (
            ({"policy": "nonsense"}, 400, "unknown policy"),
            ({"vehicles": {"connect": ["udpin:0.0.0.0:14550"]}}, 422, "vehicles.connect"),
            ({"vehicles": {"live": True}}, 422, "vehicles.live"),
            ({"speed_up": 3}, 422, "speed_up"),
            ({"speedup": "fast"}, 422, "got 'fast'"),
            ({"vehicles": {"autopilot": "inav"}}, 422, "autopilot"),
        ):
            r = await c.post("/engagements", json=body, headers=AUTH)
            assert r.status_code == code and words in r.text, (body, r.text)
        assert host.state == "idle" and plane.policies.current.id == "builtin:heuristic"
        r = await c.post("/engagements", json={"policy": "brnn", "speedup": "max"}, headers=AUTH)
        assert r.status_code == 202, r.text
        assert r.json()["policy"] == "brnn"
        pol = (await c.get("/policy")).json()
        assert pol["name"] == "brnn" and pol["previous_id"] == "builtin:heuristic"
        r = await c.post("/engagements/current/stop", headers=AUTH)
        assert r.status_code == 200, r.text
