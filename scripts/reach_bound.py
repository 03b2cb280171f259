"""How often could any pursuer catch an evader that ignores it? An upper bound (issue 12).

    .venv/bin/python scripts/reach_bound.py       # the table: docs/results/reach-bound.md
    .venv/bin/python scripts/reach_bound.py --scenario 5v2 --evader zigzag --policy brnn

The scripted evaders ``straight``, ``hover`` and ``zigzag`` (and the dash, zigzag at 0
degrees) ignore the pursuers, so each episode's evader course is fixed by its seed alone
(the world draws its noise for the whole batch at every step, whatever the pursuers do).
This flies those courses with the capture and escape rules switched off, then asks of
every evader whether ``capture.count`` pursuers could be within ``capture.radius_m`` of
it at some step before it crosses the arena's rim (or the time limit), when a pursuer
can be at most ``v t`` from where it started: the point mass caps its speed at
``v_max_m_s`` (``v`` is the larger of that and the fastest pursuer step measured in this
flight). An episode counts as catchable when every evader is. Anything the bound
ignores (acceleration and turn limits, the initial velocity, the altitude band, sharing
pursuers between evaders, catching both before the first escape) only makes capture
harder, so no policy can capture more often than the bound on the same episodes: a
target above it is out of the frozen geometry's reach.

The episodes are the evaluation's (``policy.evaluate`` flies ``--episodes`` up to 2048
in one world of seed ``--seed``), so the bound stands beside the robustness matrix's
cells (200 episodes, seed 0, the point mass and the randomized dynamics). Without
``--scenario`` / ``--evader`` it writes that table, every built-in against every evader
above, as a section of RESULTS.md (``docs/results/reach-bound.md``, put in by
``make_results.py --assemble``); ``--policy P`` prints P's success on the same episodes
beside the bound instead.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from policy.evaluate import evaluate  # noqa: E402
from policy.heuristic import HeuristicPursuer  # noqa: E402
from policy.registry import PolicySpecError, resolve_policy  # noqa: E402
from swarmcore import builtin_scenarios, load_scenario  # noqa: E402
from swarmcore.errors import ScenarioError  # noqa: E402
from swarmcore.evader import with_dash, with_evader  # noqa: E402
from swarmcore.randomization import RandomizationConfig  # noqa: E402
from swarmcore.scenario import Scenario  # noqa: E402
from swarmcore.world import BatchedWorld  # noqa: E402

#: The evaders whose course does not depend on the pursuers.
OPEN_LOOP = ("straight", "hover", "zigzag", "dash")
OUT = ROOT / "docs" / "results" / "reach-bound.md"
#: Issue 12's targets: against every scripted evader, and the BRNN against the learned one.
TARGET = 0.95
LEARNED_TARGET = 0.90
#: The section's dynamics: the robustness matrix's two point-mass worlds.
DYNAMICS: dict[str, RandomizationConfig | None] = {
    "point mass": None,
    "randomized": RandomizationConfig(),
}


def evader_scenario(scenario: Scenario, evader: str) -> Scenario:
    """``scenario`` with ``evader`` (the dash: the zigzag evader at 0 degrees)."""
    if evader not in OPEN_LOOP:
        raise ValueError(f"evader {evader!r} reacts to the pursuers; expected one of {OPEN_LOOP}")
    return with_dash(scenario) if evader == "dash" else with_evader(scenario, evader)


def catchable(
    scenario: Scenario, episodes: int, seed: int, randomization: RandomizationConfig | None = None
) -> torch.Tensor:
    """Per episode ``(B,)``: could every evader be caught, by the reach bound?
    ``randomization``: the randomized dynamics' world (each episode's pursuers then have
    their own top speed, ``BatchedWorld.rz_v_max_m_s``; the evaders' course is still
    theirs alone)."""
    sc = scenario
    world = BatchedWorld(sc, episodes, seed=seed, randomization=randomization)
    # The same world with no capture and no escape: the evaders fly their whole course.
    world.scenario = sc.model_copy(
        update={
            "capture": sc.capture.model_copy(update={"radius_m": -1.0}),
            "arena": sc.arena.model_copy(update={"radius_m": math.inf}),
        }
    )
    pursuer = HeuristicPursuer(sc)
    p0 = world.p_pos.clone()  # (B, Np, 3)
    k = sc.capture.count
    n_e = sc.n_evaders
    escaped = torch.zeros(episodes, n_e, dtype=torch.bool)
    caught = torch.zeros(episodes, n_e, dtype=torch.bool)
    # Each episode's top speed: the point mass's cap (the randomized draw), or faster if a
    # pursuer step of this flight ever was (B, 1).
    v = torch.full((episodes, 1), sc.pursuer.v_max_m_s, dtype=world.p_pos.dtype)
    if randomization is not None:
        v = world.rz_v_max_m_s.reshape(episodes, 1).clone()
    with torch.inference_mode():
        for step in range(1, sc.timing.max_steps + 1):
            before = world.p_pos.clone()
            world.step(pursuer.act(world.team_state()))
            moved = (world.p_pos - before).norm(dim=-1).amax(dim=-1, keepdim=True)
            v = torch.maximum(v, moved / sc.timing.dt_s)
            t = step * sc.timing.dt_s
            d = torch.linalg.vector_norm(world.e_pos.unsqueeze(2) - p0.unsqueeze(1), dim=-1)
            kth = d.topk(k, dim=-1, largest=False).values[..., -1]  # (B, Ne)
            reach = kth - sc.capture.radius_m <= v * t
            caught |= reach & ~escaped
            escaped |= world.e_pos[..., :2].norm(dim=-1) > sc.arena.radius_m
    return caught.all(dim=1)


def section(episodes: int, seed: int) -> str:
    """The RESULTS.md section: the bound of every built-in against every open-loop evader."""
    t0 = time.perf_counter()
    names = builtin_scenarios()
    cells = {
        (n, e, dyn): catchable(evader_scenario(load_scenario(n), e), episodes, seed, rz)
        .float()
        .mean()
        for dyn, rz in DYNAMICS.items()
        for n in names
        for e in OPEN_LOOP
    }
    rows = [
        f"| {n}, {dyn} | "
        + " | ".join(f"{100 * float(cells[n, e, dyn]):.1f} %" for e in OPEN_LOOP)
        + " |"
        for dyn in DYNAMICS
        for n in names
    ]
    below = [
        f"{n} {e} ({dyn})" for (n, e, dyn), b in cells.items() if e != "dash" and float(b) < TARGET
    ]
    verdict = (
        "Against the scripted evaders the 95 % target is above the bound in: "
        + ", ".join(below)
        + ": out of reach there for any policy."
        if below
        else "The bound is above the 95 % target against every scripted evader in every "
        "scenario: the geometry does not rule the target out anywhere, so what is missing "
        "below it is the policies' (the matrix's cells); where the bound is near 95 % the "
        "target asks for nearly a clairvoyant pursuer."
    )
    dashes = [n for n in names if float(cells[n, "dash", "point mass"]) < LEARNED_TARGET]
    dash_verdict = (
        "An evader trained as the best response to a pursuer can always dash, so the "
        "learned evader's target (the BRNN capturing it in 90 %) is out of any policy's "
        f"reach against a strong one where the dash's bound is below 90 %: {', '.join(dashes)}."
        if dashes
        else "The dash's bound is above 90 % everywhere: a strong learned evader does not "
        "rule out the learned evader's target (the BRNN capturing it in 90 %)."
    )
    return "\n".join(
        [
            "## How often could any pursuer catch them? (the reach bound)",
            "",
            f"{episodes} episodes per cell, seed {seed}, the point mass and the randomized "
            "dynamics (each episode's pursuers at their own top speed): the robustness "
            "matrix's episodes. The evaders here ignore the pursuers, so each episode's course is "
            "fixed by its seed; a cell is the share of episodes in which every evader has, "
            "at some step before it crosses the rim or the time runs out, `capture.count` "
            "pursuers whose start lies within the capture radius plus the top speed times "
            "the time (`scripts/reach_bound.py`). Everything it ignores (acceleration, "
            "turns, the initial velocity, one pursuer for two evaders, the episode ending "
            "at the first escape) only makes capture harder: no policy captures more often "
            "on these episodes. The dash is the zigzag evader at 0 degrees (the learned "
            "evader's section).",
            "",
            "| scenario | " + " | ".join(OPEN_LOOP) + " |",
            "|---|" + "---:|" * len(OPEN_LOOP),
            *rows,
            "",
            verdict + " " + dash_verdict + f" Flown in {time.perf_counter() - t0:.0f} s.",
            "",
        ]
    )


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenario", action="append", help="only these (printed, not saved)")
    ap.add_argument("--evader", action="append", choices=OPEN_LOOP, help="only these")
    ap.add_argument("--episodes", type=int, default=200)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--policy", help="print this policy's success on the same episodes too")
    ap.add_argument(
        "--dynamics", choices=("pointmass", "randomized"), default="pointmass", help="the world"
    )
    ap.add_argument("--out", type=Path, default=OUT)
    args = ap.parse_args(argv)
    if not 1 <= args.episodes <= 2048:
        ap.error(f"--episodes {args.episodes}: expected 1 to 2048 (one world, as evaluate flies)")
    torch.set_num_threads(1)
    if not (args.scenario or args.evader or args.policy or args.dynamics != "pointmass"):
        args.out.write_text(section(args.episodes, args.seed), encoding="utf-8")
        print(f"wrote {args.out}")
        return 0
    names = args.scenario or builtin_scenarios()
    try:
        scenarios = [load_scenario(n) for n in names]
    except ScenarioError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print("| scenario | evader | reach bound |" + (f" {args.policy} |" if args.policy else ""))
    print("|---|---|---:|" + ("---:|" if args.policy else ""))
    for name, base in zip(names, scenarios, strict=True):
        for evader in args.evader or OPEN_LOOP:
            sc = evader_scenario(base, evader)
            rz = RandomizationConfig() if args.dynamics == "randomized" else None
            bound = catchable(sc, args.episodes, args.seed, rz).float().mean().item()
            cell = f"| {name} | {evader} | {100 * bound:.1f} % |"
            if args.policy:
                try:
                    pol = resolve_policy(args.policy, sc)
                except PolicySpecError as exc:
                    print(f"error: {exc}", file=sys.stderr)
                    return 2
                (r,) = evaluate(sc, [pol], episodes=args.episodes, seed=args.seed, randomization=rz)
                cell += f" {100 * r.success_rate:.1f} % |"
            print(cell, flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
