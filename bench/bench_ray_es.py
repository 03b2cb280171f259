"""ES generations per minute on 3v1-fan: single process against Ray with 1 and 2 workers.

Three runs of the same fine-tuning (same seed, population, episodes, one torch thread per
process) in one invocation: in this process, on a local Ray runtime with one worker (one
slice per generation), and with two (two slices). Reported: seconds per generation (the
median of the timed generations; the first generation, which pays the workers' imports,
and the greedy probes are left out), generations per minute, the ratios the issue sets
targets for (Ray x1 within 10 % of single; x2 at least 1.6 times x1), the load average,
and whether the three runs wrote the same metrics and the same final weights.

    .venv/bin/python bench/bench_ray_es.py --generations 4
"""

from __future__ import annotations

import argparse
import csv
import itertools
import os
import statistics
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import torch

from policy.checkpoint import read_checkpoint
from policy.es import ESConfig, es_finetune
from policy.executor import Executor, LocalExecutor, RayExecutor
from policy.learned import shipped_checkpoint
from swarmcore.scenario import load_scenario


def run(cfg: ESConfig, executor: Executor, out: Path) -> tuple[list[float], list[dict], dict]:
    sc = load_scenario("3v1-fan")
    final = es_finetune(cfg, sc, out, executor=executor).parent / "final.safetensors"
    rows = list(csv.DictReader((out / "metrics.csv").open()))
    walls = [float(r.pop("wall_s")) for r in rows]
    per_gen = [b - a for a, b in itertools.pairwise(walls)]  # generation 2 on
    return per_gen, rows, read_checkpoint(final).tensors


def _warm(_: None, seconds: float) -> None:
    """Import the task code on a worker (held long enough that each worker gets one)."""
    import time

    import policy.es  # noqa: F401

    time.sleep(seconds)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--generations", type=int, default=4, help="per run, the first untimed")
    ap.add_argument("--population", type=int, default=32)
    ap.add_argument("--episodes", type=int, default=64)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    if args.generations < 3:
        ap.error("--generations must be at least 3 (the first is not timed)")
    torch.set_num_threads(1)
    init = shipped_checkpoint("brnn", "3v1-fan")
    cfg = ESConfig(
        init=str(init),
        seed=args.seed,
        threads=1,
        population=args.population,
        episodes=args.episodes,
        generations=args.generations,
        probe_every=10 * args.generations,  # probes only before and after: not timed
        probe_episodes=8,
    )
    load_before = os.getloadavg()
    results = {}
    with tempfile.TemporaryDirectory() as tmp:
        results["single"] = run(cfg, LocalExecutor(), Path(tmp) / "single")
        print(f"single: {results['single'][0]}", flush=True)
        with RayExecutor(workers=2, threads=1) as two:  # one runtime of 2 CPUs for both
            two.map(_warm, None, [2.0, 2.0])  # both workers import torch and swarmctl now
            one = RayExecutor(workers=1, threads=1)  # joins it, one slice per generation
            results["ray x1"] = run(cfg, one, Path(tmp) / "ray1")
            print(f"ray x1: {results['ray x1'][0]}", flush=True)
            results["ray x2"] = run(cfg, two, Path(tmp) / "ray2")
            print(f"ray x2: {results['ray x2'][0]}", flush=True)
    load_after = os.getloadavg()

    base_rows, base_w = results["single"][1], results["single"][2]
    same = all(
        rows == base_rows
        and w.keys() == base_w.keys()
        and all(torch.equal(w[k], base_w[k]) for k in w)
        for _, rows, w in results.values()
    )
    med = {k: statistics.median(v[0]) for k, v in results.items()}
    print(
        f"\n3v1-fan ES, population {args.population} (+1 centre) x {args.episodes} episodes, "
        f"{args.generations - 1} timed generations per run, 1 torch thread per process"
    )
    print("| run | s / generation (median) | generations / min | each |")
    print("|---|---:|---:|---|")
    for k, v in results.items():
        each = ", ".join(f"{x:.1f}" for x in v[0])
        print(f"| {k} | {med[k]:.2f} | {60 / med[k]:.2f} | {each} |")
    r1 = med["ray x1"] / med["single"]
    r2 = med["ray x1"] / med["ray x2"]
    print(f"ray x1 / single time per generation: {r1:.3f} (target <= 1.10: "
          f"{'met' if r1 <= 1.10 else 'NOT met'})")
    print(f"ray x2 speed-up over ray x1: {r2:.2f}x (target >= 1.6: "
          f"{'met' if r2 >= 1.6 else 'NOT met'})")
    print(f"same metrics and final weights in all three runs: {same}")
    print(f"load average (1, 5, 15 min) before {load_before}, after {load_after}; "
          f"{os.cpu_count()} CPUs")
    if not same:
        sys.exit(1)


if __name__ == "__main__":
    main()
