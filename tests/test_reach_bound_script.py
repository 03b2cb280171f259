"""scripts/reach_bound.py: an upper bound on any pursuer's success against an open-loop evader.

The bound's one claim is checked episode by episode: every episode a real pursuer
captures is one the bound calls catchable (on the same seeded episodes), and the bound
is not trivially true (the dash on 3v1-triangle leaves episodes no pursuer can reach).
"""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from conftest import load_script

from policy.heuristic import HeuristicPursuer, InterceptPursuer
from swarmcore import load_scenario
from swarmcore.randomization import RandomizationConfig
from swarmcore.world import BatchedWorld, Outcome

reach_bound = load_script("reach_bound")

torch.set_num_threads(1)


def _captured(
    policy_cls: type, sc: object, episodes: int, seed: int, rz: RandomizationConfig | None
) -> torch.Tensor:
    world = BatchedWorld(sc, episodes, seed=seed, randomization=rz)  # type: ignore[arg-type]
    pol = policy_cls(sc)
    with torch.inference_mode():
        while bool(world.running.any()):
            world.step(pol.act(world.team_state()))
    return world.outcome == int(Outcome.CAPTURED)


@pytest.mark.parametrize(
    ("evader", "randomized"), [("zigzag", False), ("dash", False), ("zigzag", True)]
)
def test_every_captured_episode_is_within_the_bound(evader: str, randomized: bool) -> None:
    sc = reach_bound.evader_scenario(load_scenario("3v1-triangle"), evader)
    rz = RandomizationConfig() if randomized else None
    bound = reach_bound.catchable(sc, 16, 3, rz)
    for policy in (HeuristicPursuer, InterceptPursuer):
        got = _captured(policy, sc, 16, 3, rz)
        assert not bool((got & ~bound).any()), (policy.__name__, got, bound)
    if evader == "dash":
        assert not bool(bound.all())  # a full-speed dash leaves some out of any reach


def test_an_evader_that_reacts_is_refused() -> None:
    with pytest.raises(ValueError, match="evader 'threat' reacts to the pursuers"):
        reach_bound.evader_scenario(load_scenario("5v2"), "threat")


def test_the_command_refuses_bad_values(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        reach_bound.main(["--episodes", "0"])
    assert exc.value.code == 2 and "--episodes 0: expected 1 to 2048" in capsys.readouterr().err
    assert reach_bound.main(["--scenario", "nope", "--evader", "dash"]) == 2
    assert "invalid scenario nope" in capsys.readouterr().err


def test_the_section_says_where_the_target_is_out_of_reach(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(reach_bound, "builtin_scenarios", lambda: ["3v1-triangle"])
    monkeypatch.setattr(reach_bound, "OPEN_LOOP", ("hover", "dash"))
    monkeypatch.setattr(reach_bound, "DYNAMICS", {"point mass": None})
    out = tmp_path / "reach-bound.md"
    assert reach_bound.main(["--episodes", "8", "--out", str(out)]) == 0
    text = out.read_text(encoding="utf-8")
    assert "| scenario | hover | dash |" in text
    rows = [ln for ln in text.splitlines() if ln.startswith("| 3v1-triangle, ")]
    assert [r.split(" | ")[0] for r in rows] == ["| 3v1-triangle, point mass"]
    assert all(" | 100.0 % |" in r for r in rows)  # a hovering evader: always reachable
    assert "the geometry does not rule the target out anywhere" in text  # the dash is not scripted
    assert "where the dash's bound is below 90 %: 3v1-triangle." in text
