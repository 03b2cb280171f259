"""Batched world throughput, in agent-steps per second, with the rule-based pursuer acting.

    .venv/bin/python bench/bench_world.py [--seconds 3] [--threads 1]

One agent-step is one vehicle (pursuer or evader) advanced by one world step, the
policy's action included. The baseline is batch 1 of the same scenario, measured in the
same run: the ratio column is what batching buys.
"""

from __future__ import annotations

import argparse
import time

import torch

from policy.heuristic import HeuristicPursuer
from swarmcore import BatchedWorld, load_scenario


def measure(name: str, batch: int, seconds: float) -> float:
    sc = load_scenario(name)
    world = BatchedWorld(sc, batch, seed=0)
    policy = HeuristicPursuer(sc)
    agents = sc.n_pursuers + sc.n_evaders
    steps = 0
    with torch.inference_mode():
        for _ in range(5):  # warm-up
            world.step(policy.act(world.team_state()))
        t0 = time.perf_counter()
        while time.perf_counter() - t0 < seconds:
            world.step(policy.act(world.team_state()))
            world.reset(~world.running)
            steps += 1
        elapsed = time.perf_counter() - t0
    return steps * batch * agents / elapsed


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=3.0, help="measuring time per row")
    ap.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    print(f"torch {torch.__version__}, {args.threads} thread(s), {args.seconds:.0f} s per row")
    print(f"{'scenario':<14}{'batch':>7}{'agent-steps/s':>16}{'x batch 1':>11}")
    for name in ("3v1-fan", "5v2"):
        base = None
        for batch in (1, 256, 4096):
            rate = measure(name, batch, args.seconds)
            base = base or rate
            print(f"{name:<14}{batch:>7}{rate:>16,.0f}{rate / base:>11.1f}", flush=True)


if __name__ == "__main__":
    main()
