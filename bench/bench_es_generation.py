"""One ES generation as the training pipeline flies it (issue 12: the pipeline's wall time).

    .venv/bin/python bench/bench_es_generation.py [--scenarios 3v1-fan,3v1-triangle,5v2]
        [--algo brnn] [--repeats 2]

Per scenario, the recipe of ``scripts/train_policies.mk``'s ES stage (32 perturbed
candidates and the centre, 64 episodes each on 3v1, 32 on 5v2, its sigma), the shipped
checkpoint as the centre: one generation's flight (``policy.es.fly_candidates``, all
candidates in one world, one thread as the pipeline runs it), timed on the wall clock,
best of ``--repeats``. Printed beside it: how many episode-steps the world stepped and what
share of them were of episodes still running (the rest are ended episodes the batch
carries until its slowest one ends).

To compare two trees, run it alternately with ``PYTHONPATH=<tree>`` (the script imports
``policy.es.fly_candidates`` and the candidates' flat actor, ``policy.es._Flat`` in trees
before ``policy/candidates.py``).
"""

from __future__ import annotations

import argparse
import os
import time

import torch

from policy.es import fly_candidates
from policy.learned import load_policy, shipped_checkpoint
from swarmcore import BatchedWorld, load_scenario

try:
    from policy.candidates import FlatActor
except ImportError:  # a tree before policy/candidates.py (ee60f51 and older)
    from policy.es import _Flat as FlatActor  # type: ignore[attr-defined,no-redef]

#: The recipe's (episodes per candidate, sigma) by scenario; population 32 everywhere.
RECIPE = {"3v1-fan": (64, 0.01), "3v1-triangle": (64, 0.01), "5v2": (32, 0.02)}
POPULATION = 32


def one_generation(name: str, algo: str, repeats: int) -> tuple[float, int, float]:
    sc = load_scenario(name)
    path = shipped_checkpoint(algo, name)
    if path is None:
        raise SystemExit(f"no shipped {algo} checkpoint for {name}")
    lp = load_policy(path, sc)
    flat = FlatActor(lp.actor)
    episodes, sigma = RECIPE[name]
    centre = flat.vector()
    eps = torch.randn(POPULATION // 2, centre.numel(), generator=torch.Generator().manual_seed(0))
    flats = torch.cat((centre[None], centre + sigma * eps, centre - sigma * eps))
    counts = [0, 0]
    real_step = BatchedWorld.step

    def counting_step(world: BatchedWorld, action: torch.Tensor):  # type: ignore[no-untyped-def]
        counts[0] += world.batch
        counts[1] += int(world.running.sum())
        return real_step(world, action)

    best = float("inf")
    for _ in range(repeats):
        counts[:] = [0, 0]
        BatchedWorld.step = counting_step  # type: ignore[method-assign]
        try:
            t0 = time.perf_counter()
            fly_candidates(flat, lp, sc, flats, episodes, 1_000_003, 1.5 * sc.timing.max_time_s)
            best = min(best, time.perf_counter() - t0)
        finally:
            BatchedWorld.step = real_step  # type: ignore[method-assign]
    return best, counts[0], counts[1] / max(counts[0], 1)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenarios", default="3v1-fan,3v1-triangle,5v2")
    ap.add_argument("--algo", default="brnn", choices=("brnn", "maddpg"))
    ap.add_argument("--repeats", type=int, default=2)
    args = ap.parse_args()
    torch.set_num_threads(1)
    print(f"load average {os.getloadavg()[0]:.1f}; {args.algo}, one thread")
    for name in args.scenarios.split(","):
        wall, steps, share = one_generation(name, args.algo, args.repeats)
        episodes = (POPULATION + 1) * RECIPE[name][0]
        print(
            f"{name}: {POPULATION + 1} x {RECIPE[name][0]} = {episodes} episodes, "
            f"generation {wall:.2f} s, {steps:,} episode-steps ({share:.0%} running), "
            f"{steps / wall:,.0f} episode-steps/s"
        )


if __name__ == "__main__":
    main()
