"""Drag compensation of a policy's thrust (policy/drag_comp.py): in the world model, in
eval, and through the bridge's controller (``--drag-ff``)."""

from __future__ import annotations

import json
import math

import pytest
import torch
from conftest import LOCKSTEP, spec_of_engage
from test_heuristic import LIMITS, SC, _chase
from typer.testing import CliRunner

from policy.drag_comp import DragCompensated, compensates_drag
from policy.evaluate import _DragFF, _portable, evaluate
from policy.heuristic import HeuristicPursuer, InterceptPursuer
from policy.registry import resolve_policy
from swarmcore.kinematics import GRAVITY_M_S2
from swarmctl.api.launchers import SpecLauncher
from swarmctl.api.models import StartEngagement, VehiclesOverrides
from swarmctl.cli import app
from swarmctl.embedded import fly_embedded
from swarmctl.engagement import EngagementConfig
from swarmctl.spec import EngagementSpec, SpecError


def test_a_point_mass_minded_loop_holds_its_speed_under_drag() -> None:
    """The plain P loop (no feed-forward of its own) settles at 15.4 m/s on the multirotor;
    wrapped, it holds v_max, as the rule-based pursuer's own feed-forward does, and the
    fit finds the airframe's drag."""
    v_max = LIMITS.v_max_m_s
    bare, _ = _chase(HeuristicPursuer(SC, drag_ff=False), "multirotor", 25.0)  # type: ignore[arg-type]
    wrapped = DragCompensated(HeuristicPursuer(SC, drag_ff=False), SC)
    held, vel = _chase(wrapped, "multirotor", 25.0)  # type: ignore[arg-type]
    assert float(bare[-50:].mean()) < 0.8 * v_max
    assert float(held[-50:].min()) > 0.95 * v_max
    assert bool(torch.isfinite(vel).all())
    k = wrapped.comp.observer.k_1_m
    k_true = GRAVITY_M_S2 * math.tan(LIMITS.tilt_max_rad) / v_max**2
    assert k is not None and torch.allclose(k, torch.full_like(k, k_true), rtol=0.2)


def test_on_the_point_mass_it_barely_moves_the_actions() -> None:
    wrapped = DragCompensated(HeuristicPursuer(SC, drag_ff=False), SC)
    speeds, _ = _chase(wrapped, "pointmass", 30.0)  # type: ignore[arg-type]
    ref, _ = _chase(HeuristicPursuer(SC, drag_ff=False), "pointmass", 30.0)
    gap = (speeds - ref).abs()
    assert float(gap.max()) < 0.2 and float(gap.mean()) < 0.02, (gap.max(), gap.mean())


def test_a_policy_that_cancels_drag_itself_is_refused() -> None:
    assert compensates_drag(HeuristicPursuer(SC))
    assert not compensates_drag(HeuristicPursuer(SC, drag_ff=False))
    assert not compensates_drag(InterceptPursuer(SC))
    with pytest.raises(ValueError, match="heuristic cancels drag itself"):
        DragCompensated(HeuristicPursuer(SC), SC)
    once = DragCompensated(InterceptPursuer(SC), SC)
    assert compensates_drag(once)
    with pytest.raises(ValueError, match=r"intercept\+drag-ff cancels drag itself"):
        DragCompensated(once, SC)


def test_evaluate_flies_a_compensated_checkpoint_from_its_bytes() -> None:
    brnn = resolve_policy("brnn", SC)
    wrapped = DragCompensated(brnn, SC)
    portable = _portable(wrapped)
    assert isinstance(portable, _DragFF) and isinstance(portable.inner, tuple)
    (res,) = evaluate(SC, [wrapped], episodes=4, seed=1, dynamics="multirotor")
    assert res.policy == f"{brnn.name}+drag-ff" and res.dynamics == "multirotor"
    assert res.successes >= 3


def test_eval_drag_ff_wraps_what_does_not_compensate_itself() -> None:
    res = CliRunner().invoke(
        app,
        ["eval", "-s", "3v1-fan", "-p", "heuristic,intercept", "-n", "2", "--dynamics",
         "multirotor", "--drag-ff", "--json"],
    )  # fmt: skip
    assert res.exit_code == 0, res.output
    names = [json.loads(line)["policy"] for line in res.stdout.strip().splitlines()]
    assert names == ["heuristic", "intercept+drag-ff"]


@pytest.mark.parametrize(
    ("flags", "want"), [([], None), (["--drag-ff"], True), (["--no-drag-ff"], False)]
)
def test_engage_flags_set_drag_ff_or_leave_it_to_the_vehicles(
    flags: list[str], want: bool | None
) -> None:
    spec = spec_of_engage(["--scenario", "3v1-fan", "--dynamics", "multirotor", *flags])
    assert spec.vehicles.drag_ff is want
    assert spec.vehicles.drag_ff_on is (want is not False)


def test_the_spec_and_a_start_request_take_drag_ff() -> None:
    """Unset, it is on where the pursuers have drag: real vehicles, the multirotor mock."""
    assert EngagementSpec.build({}).vehicles.drag_ff is None
    assert EngagementSpec.build({}).vehicles.drag_ff_on is False  # the point-mass mock
    multirotor = {"dynamics": "multirotor"}
    assert EngagementSpec.build({"vehicles": multirotor}).vehicles.drag_ff_on is True
    real = {"connect": ["udpin:127.0.0.1:14550"]}
    assert EngagementSpec.build({"vehicles": real}).vehicles.drag_ff_on is True
    off = EngagementSpec.build({"vehicles": {**real, "drag_ff": False}}).vehicles
    assert off.drag_ff_on is False
    # A start request over serve's defaults: the same resolution (serve flies the spec).
    launcher = SpecLauncher(EngagementSpec())
    req = StartEngagement.model_validate({"vehicles": multirotor})
    assert launcher.plan(req).spec.vehicles.drag_ff_on is True
    req = StartEngagement.model_validate({"vehicles": {**multirotor, "drag_ff": False}})
    assert launcher.plan(req).spec.vehicles.drag_ff_on is False
    assert launcher.plan(StartEngagement()).spec.vehicles.drag_ff_on is False
    assert EngagementSpec.build({"vehicles": {"drag_ff": True}}).vehicles.drag_ff is True
    with pytest.raises(SpecError) as err:
        EngagementSpec.build({"vehicles": {"drag_ff": "sometimes"}})
    assert "vehicles.drag_ff" in err.value.fields
    assert VehiclesOverrides(drag_ff=True).drag_ff is True  # type: ignore[attr-defined]


async def test_the_controller_compensates_on_the_multirotor_mock() -> None:
    """Lead pursuit (no feed-forward of its own) through the bridge with --drag-ff against
    the multirotor mock: the controller fits a drag and the engagement flies to its end."""
    sc = SC.model_copy(update={"capture": SC.capture.model_copy(update={"radius_m": 60.0})})
    seen = {}

    def start(bridge: object, sitl: object) -> None:
        seen["ctl"] = bridge.controller  # type: ignore[attr-defined]

    result = await fly_embedded(
        sc,
        resolve_policy("intercept", sc),
        seed=3,
        speedup=LOCKSTEP,
        config=EngagementConfig(discover_timeout_s=3.0, position_timeout_s=3.0),
        dynamics="multirotor",
        drag_ff=True,
        on_start=start,
    )
    assert result.outcome == "captured", result.reason
    comp = seen["ctl"].drag_ff  # type: ignore[attr-defined]
    assert comp is not None
    k = comp.observer.k_1_m
    assert k is not None and bool(torch.isfinite(k).all()) and float(k.max()) > 0.0
