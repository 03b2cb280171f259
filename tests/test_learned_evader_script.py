"""``scripts/learned_evader_results.py``: the dash reference column and its verdict line."""

from __future__ import annotations

import math
from types import ModuleType
from typing import Any

import pytest
import torch
from conftest import load_script

from swarmcore import load_scenario
from swarmcore.world import BatchedWorld, Outcome


@pytest.fixture(scope="module")
def script() -> ModuleType:
    return load_script("learned_evader_results")


def test_the_dash_flies_full_speed_straight_out_of_the_arena(script: ModuleType) -> None:
    base = load_scenario("3v1-fan")
    sc = script.dash(base)
    assert sc.evader.strategy == "zigzag" and sc.evader.zigzag_angle_deg == 0.0
    # Nothing else of the frozen scenario changes.
    a, b = base.model_dump(), sc.model_dump()
    a.pop("evader"), b.pop("evader")
    assert a == b
    world = BatchedWorld(sc, 4, seed=3)
    world.p_active[:] = False  # alone: nobody to dodge
    hover = torch.zeros(4, sc.n_pursuers, 3)
    hover[..., 0], hover[..., 2] = math.pi / 2, 1.0
    headings = []
    for _ in range(1000):
        world.step(hover)
        if bool(world.running.any()):
            v = world.e_vel[:, 0]
            headings.append(torch.atan2(v[:, 1], v[:, 0]).clone())
    assert (world.outcome == int(Outcome.ESCAPED)).all()
    # Past its turn onto the course, one heading at the cap (no weave).
    late = torch.stack(headings[50:])
    assert float((late - late[0]).abs().max()) < 0.05
    assert float(world.e_vel[:, 0].norm(dim=-1).max()) <= sc.evader.v_max_m_s + 1e-3


def _row(success: float) -> dict[str, Any]:
    return {
        "success_rate": success,
        "success_ci95": [max(success - 0.02, 0.0), min(success + 0.02, 1.0)],
        "capture_time_s_mean": 30.0 if success else None,
        "escape_rate": 1.0 - success,
    }


@pytest.mark.parametrize(
    ("dash", "says"), [(0.5, "need only find the dash"), (0.95, "leaves room")]
)
def test_the_dash_line_says_whether_the_geometry_leaves_room(
    script: ModuleType, dash: float, says: str
) -> None:
    cells = {"threat": _row(0.7), "dash": _row(dash), "learned": _row(0.01)}
    part = {"scenario": "3v1-fan", "episodes": 10, "seed": 0, "training": {}, "wall_s": 1.0}
    part["rows"] = {"heuristic": cells, "brnn": {**cells, "dash": _row(dash / 2)}}
    text = "\n".join(script.scenario_table(part))
    assert says in text and "(heuristic)" in text
    # A part saved before the dash column renders with it marked, not a crash.
    old = {**part, "rows": {"brnn": {"threat": _row(0.9), "learned": _row(0.1)}}}
    assert "not flown" in "\n".join(script.scenario_table(old))
