"""``scripts/velocity_memory.py``: the memory pursuer's average, and its table."""

from __future__ import annotations

import math
from dataclasses import replace
from types import ModuleType

import pytest
import torch
from conftest import load_script

from policy.evaluate import evaluate
from policy.heuristic import InterceptPursuer
from swarmcore import BatchedWorld, load_scenario
from swarmcore.evader import with_evader


@pytest.fixture(scope="module")
def script() -> ModuleType:
    return load_script("velocity_memory")


def test_the_average_restarts_at_zero_and_follows_the_velocity(script: ModuleType) -> None:
    sc = load_scenario("3v1-triangle")
    pursuer = script.MemoryIntercept(sc, tau_s=4.0)
    state = BatchedWorld(sc, 3, seed=1).observed_state()
    pursuer.act(state)
    assert torch.equal(pursuer.avg, state.e_vel)  # t = 0: the velocity itself
    later = replace(state, e_vel=state.e_vel + 1.0, t_s=state.t_s + sc.timing.dt_s)
    pursuer.act(later)
    alpha = 1.0 - math.exp(-sc.timing.dt_s / 4.0)
    assert torch.allclose(pursuer.avg, state.e_vel + alpha)
    pursuer.act(state)  # a new chunk: every episode back at t = 0
    assert torch.equal(pursuer.avg, state.e_vel)
    with pytest.raises(ValueError, match="positive"):
        script.MemoryIntercept(sc, tau_s=0.0)


def test_a_memory_of_one_step_is_lead_pursuit(script: ModuleType) -> None:
    sc = with_evader(load_scenario("3v1-fan"), "zigzag")
    plain, short = evaluate(
        sc, [InterceptPursuer(sc), script.MemoryIntercept(sc, tau_s=1e-6)], episodes=6, seed=3
    )
    assert short.successes == plain.successes
    assert short.capture_times_s == pytest.approx(plain.capture_times_s)
    (longer,) = evaluate(sc, [script.MemoryIntercept(sc, tau_s=8.0)], episodes=6, seed=3)
    assert longer.capture_times_s != pytest.approx(plain.capture_times_s)  # it acts


def test_the_table_and_bad_values(script: ModuleType, capsys: pytest.CaptureFixture[str]) -> None:
    assert script.main(["--scenario", "3v1-fan", "--episodes", "2"]) == 0
    rows = [r for r in capsys.readouterr().out.splitlines() if r.startswith("| 3v1-fan |")]
    assert len(rows) == 2 + len(script.VARIANTS)
    assert rows[1].startswith("| 3v1-fan | intercept |")
    with pytest.raises(SystemExit):
        script.main(["--episodes", "0"])
    assert "--episodes 0: at least 1" in capsys.readouterr().err
