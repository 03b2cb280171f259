"""``--dynamics multirotor`` end to end: the spec field and its flags (engage, sitl, eval),
and engagements flown through the bridge against the multirotor mock on the lockstep clock
in both autopilot profiles."""

from __future__ import annotations

import asyncio
import json
import math
from pathlib import Path
from typing import Any

import pytest
from conftest import LOCKSTEP
from typer.testing import CliRunner

from policy.registry import resolve_policy
from swarmcore.scenario import Scenario, load_scenario
from swarmctl.cli import app
from swarmctl.embedded import fly_embedded
from swarmctl.engagement import EngagementConfig
from swarmctl.spec import EngagementSpec, SpecError

FAST = EngagementConfig(discover_timeout_s=3.0, position_timeout_s=3.0)


def _short(radius_m: float = 150.0) -> Scenario:
    """3v1-fan with a wide capture radius: a capture within seconds."""
    sc = load_scenario("3v1-fan")
    return sc.model_copy(update={"capture": sc.capture.model_copy(update={"radius_m": radius_m})})


def test_the_spec_refuses_dynamics_it_cannot_fly() -> None:
    spec = EngagementSpec.build({"vehicles": {"dynamics": "multirotor", "v_top_m_s": 13.0}})
    assert spec.vehicles.dynamics == "multirotor" and spec.vehicles.v_top_m_s == 13.0
    assert EngagementSpec.build({}).vehicles.dynamics == "pointmass"
    cases = [
        ({"connect": ["udpin:0.0.0.0:14550"], "dynamics": "multirotor"}, "vehicles.dynamics"),
        ({"v_top_m_s": 13.0}, "vehicles.v_top_m_s"),
        ({"dynamics": "multirotor", "v_top_m_s": -2.0}, "vehicles.v_top_m_s"),
        ({"dynamics": "rocket"}, "vehicles.dynamics"),
    ]
    for vehicles, field in cases:
        with pytest.raises(SpecError) as err:
            EngagementSpec.build({"vehicles": vehicles})
        assert field in err.value.fields, err.value.problems


@pytest.mark.parametrize(
    ("args", "says"),
    [
        (["engage", "--v-top", "12"], "--v-top"),
        (["engage", "--dynamics", "rocket"], "--dynamics"),
        (["sitl", "--dynamics", "rocket"], "'rocket'"),
        (["sitl", "--v-top", "12"], "--dynamics multirotor"),
        (["sitl", "--dynamics", "multirotor", "--v-top", "0"], "v_top_m_s"),
        (["eval", "--dynamics", "rocket", "-n", "1"], "'rocket'"),
    ],
)
def test_the_flags_refuse_bad_values_by_name(args: list[str], says: str) -> None:
    res = CliRunner().invoke(app, args)
    assert res.exit_code != 0
    assert says in res.output, res.output


def test_eval_flies_the_multirotor_world() -> None:
    res = CliRunner().invoke(
        app, ["eval", "-s", "3v1-fan", "-p", "intercept", "-n", "4", "--dynamics", "multirotor",
              "--json"]
    )
    assert res.exit_code == 0, res.output
    row = json.loads(res.stdout.strip().splitlines()[-1])
    assert row["dynamics"] == "multirotor" and row["episodes"] == 4


@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
def test_engage_dynamics_multirotor_on_the_lockstep_clock(
    autopilot: str, tmp_path: Path
) -> None:
    scenario = tmp_path / "short.toml"
    scenario.write_text(_short().to_toml(), encoding="utf-8")
    res = CliRunner().invoke(
        app,
        ["engage", "--scenario", str(scenario), "--dynamics", "multirotor", "--v-top", "14",
         "--autopilot", autopilot, "--speedup", "max", "--seed", "3", "--json"],
    )
    assert res.exit_code == 0, res.output
    out = json.loads(res.stdout.strip().splitlines()[-1])
    assert out["outcome"] == "captured", out["reason"]
    assert out["loop"]["deadline_misses"] == 0 and out["loop"]["policy_errors"] == 0
    assert out["loop"]["drag_ff"] is True  # on by default where the pursuers have drag
    assert sorted(out["held"]) == [1, 2, 3]


def test_engage_says_when_it_compensates_drag(tmp_path: Path) -> None:
    """The summary names drag compensation where it flew (on by default on the
    multirotor), and not where --no-drag-ff turned it off."""
    scenario = tmp_path / "short.toml"
    scenario.write_text(_short().to_toml(), encoding="utf-8")
    base = ["engage", "--scenario", str(scenario), "--dynamics", "multirotor", "--speedup",
            "max", "--seed", "3"]  # fmt: skip
    on = CliRunner().invoke(app, base)
    assert on.exit_code == 0, on.output
    assert "drag compensation: on" in on.stdout
    off = CliRunner().invoke(app, [*base, "--no-drag-ff"])
    assert off.exit_code == 0, off.output
    assert "drag compensation" not in off.stdout and "loop:" in off.stdout


async def test_the_bridge_sees_the_multirotors_attitude() -> None:
    """ATTITUDE carries the multirotor's body attitude: what the bridge receives is what
    the mock flies (sampled through an engagement, ATTITUDE at 10 Hz)."""
    sc = _short(radius_m=60.0)
    errors: list[float] = []
    seen: dict[str, Any] = {}

    async def sample(bridge: Any, sitl: Any) -> None:
        while not bridge.controller.engaged:
            await bridge.clock.sleep(0.05)
        while sitl.outcome.name == "RUNNING":
            await bridge.clock.sleep(0.35)
            truth = sitl.truth().p_rpy[0].double().numpy()
            got = bridge.telemetry.rpy_enu_rad[0]
            d = (got - truth + math.pi) % (2 * math.pi) - math.pi
            errors.append(float(abs(d[:, :2]).max()))

    def start(bridge: Any, sitl: Any) -> None:
        seen["sitl"] = sitl
        seen["task"] = asyncio.ensure_future(sample(bridge, sitl))

    result = await fly_embedded(
        sc,
        resolve_policy("heuristic", sc),
        seed=3,
        speedup=LOCKSTEP,
        config=FAST,
        dynamics="multirotor",
        on_start=start,
    )
    seen["task"].cancel()
    assert seen["sitl"].dynamics is not None
    assert result.outcome in ("captured", "escaped", "timeout"), result.reason
    assert len(errors) >= 5
    errors.sort()
    # Within one telemetry period of the truth (the vehicles roll at up to 220 deg/s).
    assert errors[len(errors) // 2] < math.radians(3.0), errors
