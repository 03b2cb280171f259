"""What losing a pursuer costs, in the world model alone (no MAVLink): the bound the
bridge's "pursuer lost at t" figures are measured against.

Every policy flies the same seeded batch of episodes twice: with the whole team, and with
pursuer ``--lost`` (index from 0; ``random``: one random pursuer per episode, as
``swarmctl eval --team-loss 1@S``) out of the team from ``--at`` seconds on. Out of the
team means what the bridge does with a stale pursuer and what PX4's offboard-loss
failsafe does with the vehicle: the policy no longer sees it (``p_active`` false, the
BRNN takes the smaller team), it stops where it is, and the capture rule no longer
counts it. The mechanism is the world's own (``swarmcore.team_loss.TeamLoss``), the one
``eval --team-loss`` and training's dropout use.

    .venv/bin/python bench/bench_team_loss.py --scenario 5v2 --episodes 1000
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from policy.evaluate import wilson_interval
from policy.registry import resolve_policy
from swarmcore.scenario import load_scenario
from swarmcore.team_loss import TeamLoss
from swarmcore.world import BatchedWorld, Outcome


def fly(
    scenario_name: str, spec: str, n: int, seed: int, lost: int | str | None, at_s: float
) -> dict:
    sc = load_scenario(scenario_name)
    pol = resolve_policy(spec, sc)
    loss = None
    if lost is not None:
        who = None if lost == "random" else (int(lost),)
        loss = TeamLoss(count=1, at_s=at_s, pursuers=who)
    world = BatchedWorld(sc, n, seed=seed, team_loss=loss)
    with torch.inference_mode():
        while bool(world.running.any()):
            world.step(pol.act(world.observed_state()))
    out = world.outcome
    k = int((out == Outcome.CAPTURED).sum())
    ct = world.capture_time_s()
    ct = ct[torch.isfinite(ct)]
    return {
        "captured": k,
        "escaped": int((out == Outcome.ESCAPED).sum()),
        "n": n,
        "capture_s": float(ct.mean()) if len(ct) else math.nan,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--scenario", default="5v2")
    ap.add_argument("--policies", default="heuristic,intercept,brnn,maddpg")
    ap.add_argument("--episodes", type=int, default=1000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument(
        "--lost", default="0", help="pursuer index(es) lost, comma-separated, or random"
    )
    ap.add_argument("--at", type=float, default=10.0, help="seconds into the episode")
    args = ap.parse_args()
    torch.set_num_threads(1)
    lost: list[int | str] = [x if x == "random" else int(x) for x in args.lost.split(",") if x]
    print(
        f"{args.scenario}, {args.episodes} episodes from seed {args.seed}, pursuer lost at "
        f"{args.at:g} s (index from 0)"
    )
    print(
        f"{'policy':10} {'team':>12} {'success':>8} {'95 % CI':>12} {'escaped':>8} {'capture s':>9}"
    )
    t0 = time.perf_counter()
    for spec in [p for p in args.policies.split(",") if p]:
        for who in [None, *lost]:
            r = fly(args.scenario, spec, args.episodes, args.seed, who, args.at)
            lo, hi = wilson_interval(r["captured"], r["n"])
            team = "whole" if who is None else f"p{who} lost" if who != "random" else "1 random"
            print(
                f"{spec:10} {team:>12} {100 * r['captured'] / r['n']:7.1f}% "
                f"{f'{100 * lo:.0f}-{100 * hi:.0f}':>12} {r['escaped']:8d} {r['capture_s']:9.1f}",
                flush=True,
            )
    print(f"\nwall {time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
