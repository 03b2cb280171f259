"""DAgger from privileged teachers (``policy/distill.py``, ``swarmctl distill``) and the
course-reading scripted teacher (``policy/course.py``): assignment covers every evader,
the labels line up with the states they label, a short real run writes loadable
checkpoints with their provenance, and every bad option is refused by name."""

from __future__ import annotations

import csv
import math
from pathlib import Path

import pytest
import torch
from pydantic import ValidationError
from typer.testing import CliRunner

from policy.checkpoint import read_checkpoint
from policy.course import CoursePursuer
from policy.distill import DistillConfig, distill
from policy.errors import TrainingError
from policy.evaluate import evaluate
from policy.heuristic import InterceptPursuer, lead_time_s
from policy.learned import load_policy, shipped_checkpoint
from policy.registry import resolve_policy
from swarmcore import load_scenario
from swarmcore.evader import with_evader
from swarmcore.world import TeamState
from swarmctl.cli import app

torch.set_num_threads(1)
runner = CliRunner()
FAN = shipped_checkpoint("brnn", "3v1-fan")
#: A run of seconds: one round, two episodes per evader, a few updates and probes.
TINY = {"rounds": 1, "envs": 2, "updates": 3, "batch_size": 16, "probe_episodes": 2}


def _state(p_pos: list[list[float]], e_pos: list[list[float]], active: list[bool]) -> TeamState:
    n_p, n_e = len(p_pos), len(e_pos)
    return TeamState(
        p_pos=torch.tensor([p_pos]),
        p_vel=torch.zeros(1, n_p, 3),
        p_rpy=torch.zeros(1, n_p, 3),
        p_active=torch.tensor([active]),
        e_pos=torch.tensor([e_pos]),
        e_vel=torch.zeros(1, n_e, 3),
        e_active=torch.ones(1, n_e, dtype=torch.bool),
        t_s=torch.zeros(1),
    )


def test_lead_time_meets_the_evader() -> None:
    r = torch.tensor([[300.0, 0.0, 0.0]])
    v_e = torch.tensor([[0.0, 10.0, 0.0]])
    t = lead_time_s(r, v_e, 20.0, 200.0)
    meet = r + v_e * t.unsqueeze(-1)
    assert torch.allclose(meet.norm(dim=-1), 20.0 * t, rtol=1e-5)
    assert float(lead_time_s(r, v_e, 20.0, 5.0)) == 5.0  # the horizon caps it


def test_assignment_covers_every_evader_with_the_capture_count() -> None:
    sc = load_scenario("5v2")  # capture.count 2
    # Four pursuers beside evader 0, one beside evader 1: nearest-evader pursuit would
    # send four to evader 0; the assignment sends a second pursuer to evader 1.
    pos = [[0.0, 0.0, 100.0], [10.0, 0.0, 100.0], [0.0, 10.0, 100.0], [5, 5, 100], [990, 0, 100]]
    state = _state(pos, [[50.0, 0.0, 100.0], [1000.0, 0.0, 100.0]], [True] * 5)
    course = CoursePursuer(sc)
    t_go = lead_time_s(
        state.e_pos.unsqueeze(1) - state.p_pos.unsqueeze(2),
        torch.zeros(1, 5, 2, 3),
        sc.pursuer.v_max_m_s,
        200.0,
    )
    idx = course.assign(state, t_go)[0].tolist()
    assert idx.count(0) >= 2 and idx.count(1) >= 2 and idx[4] == 1
    # A lost pursuer counts for nothing: with pursuer 4 out, two of the others go to 1.
    lost = _state(pos, [[50.0, 0.0, 100.0], [1000.0, 0.0, 100.0]], [True] * 4 + [False])
    idx = course.assign(lost, t_go)[0].tolist()
    assert sum(1 for i in range(4) if idx[i] == 1) == 2


def test_course_refuses_bad_parameters_and_is_a_policy_spec() -> None:
    sc = load_scenario("5v2")
    for bad in ({"memory_s": 0.0}, {"terminal_m": -1.0}, {"horizon_s": math.nan}):
        with pytest.raises(ValueError, match=next(iter(bad))):
            CoursePursuer(sc, **bad)
    assert isinstance(resolve_policy("course", sc), CoursePursuer)


@pytest.mark.slow
def test_course_beats_lead_pursuit_against_the_zigzag_evader() -> None:
    sc = with_evader(load_scenario("5v2"), "zigzag")
    pols = [CoursePursuer(sc), InterceptPursuer(sc)]
    course, intercept = evaluate(sc, pols, episodes=64)
    assert course.successes > intercept.successes


def test_config_refuses_bad_values_by_name() -> None:
    init = str(FAN)
    cases = [
        ({"evaders": {"dash": 1.0}}, "unknown evader"),
        ({"evaders": {"threat": 0.0, "zigzag": 1.0}}, "weight of 'threat'"),
        ({"evaders": {"threat": 1.0, "straight": 1.0}}, "no teacher for evader.*straight"),
        ({"teachers": {"hover": "course"}}, "teacher.*hover.*does not fly"),
        ({"teachers": {"zigzag": " "}}, "teacher of 'zigzag' is empty"),
        ({"rounds": 0}, "rounds"),
        ({"noise": -0.1}, "noise"),
        ({"bogus": 1}, "bogus"),
        ({"randomization": {"latency_s": [0.0, -1.0]}}, "randomization"),
    ]
    for extra, match in cases:
        with pytest.raises(ValidationError, match=match):
            DistillConfig(init=init, **extra)
    # An evader left out of [teachers] keeps its default teacher.
    cfg = DistillConfig(init=init, teachers={"zigzag": "intercept"})
    assert cfg.teachers == {"threat": "init", "zigzag": "intercept"}


def test_init_teaching_itself_has_nothing_to_learn(tmp_path: Path) -> None:
    """The student starts as the init: with the init as its only teacher, every label is
    what the student already commands on that very observation (loss zero)."""
    sc = load_scenario("3v1-fan")
    cfg = DistillConfig(init=str(FAN), evaders={"threat": 1.0}, lr=1e-9, **TINY)
    distill(cfg, sc, tmp_path / "run")
    rows = list(csv.DictReader((tmp_path / "run" / "metrics.csv").open()))
    assert len(rows) == 1 and float(rows[0]["threat_loss"]) < 1e-10


def test_a_short_run_writes_checkpoints_with_their_provenance(tmp_path: Path) -> None:
    sc = load_scenario("3v1-fan")
    out = tmp_path / "run"
    cfg = DistillConfig(init=str(FAN), save_probes=True, **TINY)
    best = distill(cfg, sc, out)
    assert best == out / "best.safetensors"
    for name in ("final.safetensors", "probe-r000.safetensors", "probe-r001.safetensors"):
        assert (out / name).is_file()
    ck = read_checkpoint(best)
    training = ck.meta["training"]
    assert training["stage"] == "distill"
    assert training["init_sha256"] == read_checkpoint(FAN).sha256
    assert training["config"]["teachers"] == {"threat": "init", "zigzag": "course"}
    assert set(ck.meta["evaluation"]["probe_by_evader"]) == {"threat", "zigzag"}
    assert ck.meta["evaluation"]["within_shipping_bar"] is True  # round 0 is its own bar
    load_policy(best, sc)  # flies the scenario as the init did
    rows = list(csv.DictReader((out / "metrics.csv").open()))
    assert [r["round"] for r in rows] == ["1"] and int(rows[0]["samples"]) > 0
    with pytest.raises(TrainingError, match="holds a distillation run"):
        distill(cfg, sc, out)


def test_randomized_rounds_fly_other_dynamics(tmp_path: Path) -> None:
    """[randomization] reaches the rounds' worlds and the probes: on the same seeds the
    student's episodes (their labels) and its probes differ from the frozen world's."""
    sc = load_scenario("3v1-fan")
    runs = {}
    for name, extra in (("frozen", {}), ("randomized", {"randomization": {}})):
        cfg = DistillConfig(init=str(FAN), evaders={"threat": 1.0}, lr=1e-9, **TINY, **extra)
        distill(cfg, sc, tmp_path / name)
        runs[name] = next(csv.DictReader((tmp_path / name / "metrics.csv").open()))
    assert runs["frozen"]["samples"] != runs["randomized"]["samples"]
    assert (
        runs["frozen"]["threat_probe_capture_time_s"]
        != runs["randomized"]["threat_probe_capture_time_s"]
    )
    meta = read_checkpoint(tmp_path / "randomized" / "final.safetensors").meta
    assert meta["training"]["config"]["randomization"] is not None


def test_run_errors_name_the_problem(tmp_path: Path) -> None:
    sc = load_scenario("3v1-fan")
    bad_teacher = DistillConfig(init=str(FAN), teachers={"zigzag": "nobody"}, **TINY)
    with pytest.raises(TrainingError, match=r"\[teachers\] zigzag = 'nobody'"):
        distill(bad_teacher, sc, tmp_path / "a")
    assert not (tmp_path / "a").exists()  # refused before anything was written
    no_own = DistillConfig(
        init=str(FAN), evaders={"zigzag": 1.0}, teachers={"zigzag": "course"}, **TINY
    )
    with pytest.raises(TrainingError, match=r"shipping_bar.*'threat'"):
        distill(no_own, sc, tmp_path / "b")


def test_cli_refuses_bad_options_before_any_work(tmp_path: Path) -> None:
    base = ["distill", "-s", "3v1-fan", "--init", str(FAN), "--out", str(tmp_path / "o")]
    r = runner.invoke(app, [*base, "--rounds", "0"])
    assert r.exit_code != 0 and "rounds" in r.output
    cfg = tmp_path / "c.toml"
    cfg.write_text('[teachers]\nzigzag = "nobody"\n', encoding="utf-8")
    r = runner.invoke(app, [*base, "--config", str(cfg)])
    assert r.exit_code != 0 and "[teachers] zigzag = 'nobody'" in r.output
    r = runner.invoke(
        app, ["distill", "-s", "3v1-fan", "--init", str(tmp_path / "x"), "--out", "o"]
    )
    assert r.exit_code != 0 and "no such checkpoint" in r.output
    assert not (tmp_path / "o").exists()
