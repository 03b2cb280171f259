"""ES generations per minute on 3v1-fan: single process against Ray with 1 and 2 workers.

One fine-tuning run (same seed, population, episodes, one torch thread per process)
whose generations are flown in turn by the three configurations: in this process, on a
local Ray runtime with one worker (one slice per generation), and with two (two
slices). Rounds of three generations, the order rotated each round (single, x1, x2;
x1, x2, single; x2, single, x1; ...), so that a machine shared with other work loads
the three alike: a run after a run would compare the load of one stretch of time with
another's. The first generation, which pays the imports, and the greedy probes (before
and after only) are not timed.

Reported: seconds per generation of each configuration (median, and each), generations
per minute, the ratios the issue sets targets for (Ray x1 within 10 % of single; x2 at
least 1.6 times x1), both as the ratio of the medians and as the median over rounds of
the ratio within a round, the load average at each round, and whether the interleaved
run wrote the same metrics and final weights as a run flown in this process alone (the
claim that the executor changes nothing; ``--no-check`` skips that run).

``--paired`` flies every timed generation on all three configurations instead, one
after the other (the order rotated), and hands the ES one of the three results, which
must be the same bits: the generations of a run differ in work (episodes end at a
capture), so ratios within a generation compare the same episodes.

    .venv/bin/python bench/bench_ray_es.py --rounds 3
    .venv/bin/python bench/bench_ray_es.py --paired --rounds 4
"""

from __future__ import annotations

import argparse
import csv
import itertools
import os
import statistics
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import torch

from policy.checkpoint import read_checkpoint
from policy.es import ESConfig, es_finetune
from policy.executor import Executor, LocalExecutor, RayExecutor
from policy.learned import shipped_checkpoint
from swarmcore.scenario import load_scenario

CONFIGS = ("single", "ray x1", "ray x2")


def _timed(job: tuple[Callable[[Any, Any], Any], Any], task: Any) -> tuple[Any, float]:
    """``fn(shared, task)`` and the CPU seconds its process spent on it (where it ran)."""
    fn, shared = job
    c = time.process_time()
    out = fn(shared, task)
    return out, time.process_time() - c


class Rotating:
    """An executor flying generation ``g`` (its ``g``-th ``map``) on ``plan[g]``, and
    the CPU time of each of its tasks."""

    def __init__(self, execs: dict[str, Executor], plan: list[str]) -> None:
        self.execs, self.plan, self.g = execs, plan, 0
        self.workers = execs[plan[0]].workers
        self.loads: list[float] = []  # the 1-minute load average as each generation ends
        self.cpu: list[list[float]] = []  # per generation: each task's CPU seconds

    def map(
        self,
        fn: Callable[[Any, Any], Any],
        shared: Any,
        tasks: Sequence[Any],
        *,
        on_done: Callable[[int], None] | None = None,
    ) -> list[Any]:
        if self.g >= len(self.plan):
            raise RuntimeError("more generations than planned")
        done = self.execs[self.plan[self.g]].map(_timed, (fn, shared), tasks, on_done=on_done)
        out = [r for r, _ in done]
        self.cpu.append([c for _, c in done])
        self.loads.append(os.getloadavg()[0])
        self.g += 1
        if self.g < len(self.plan):
            self.workers = self.execs[self.plan[self.g]].workers  # read before the next map
        return out

    def close(self) -> None:
        pass


class Paired:
    """An executor flying each generation's tasks on every configuration, one after the
    other (the order rotated each generation), and handing the ES one result: the three
    fly the same work, so their ratio within a generation is not a ratio of different
    generations' episodes. Their results must be the same, bit for bit. Generation 1
    (imports, the first build of the policy) flies in this process alone, untimed."""

    def __init__(self, execs: dict[str, Executor]) -> None:
        self.execs, self.g = execs, 0
        self.workers = execs["ray x2"].workers  # the ES cuts a generation into 2 slices
        self.walls: list[dict[str, float]] = []
        self.cpu: list[dict[str, list[float]]] = []
        self.loads: list[float] = []
        self.same = True

    def map(
        self,
        fn: Callable[[Any, Any], Any],
        shared: Any,
        tasks: Sequence[Any],
        *,
        on_done: Callable[[int], None] | None = None,
    ) -> list[Any]:
        self.g += 1
        if self.g == 1:
            return LocalExecutor().map(fn, shared, tasks, on_done=on_done)
        k = (self.g - 2) % len(CONFIGS)
        order = CONFIGS[k:] + CONFIGS[:k]
        wall: dict[str, float] = {}
        cpu: dict[str, list[float]] = {}
        results = []
        for c in order:
            t = time.monotonic()
            if c == "ray x1":  # one worker: the slices one at a time (a runtime of 2 CPUs
                # would run a map's two tasks at once, whatever RayExecutor.workers says)
                done = [self.execs[c].map(_timed, (fn, shared), [x])[0] for x in tasks]
            else:
                done = self.execs[c].map(_timed, (fn, shared), tasks)
            wall[c] = time.monotonic() - t
            cpu[c] = [x for _, x in done]
            results.append([r for r, _ in done])
        first = results[0]
        for other in results[1:]:
            self.same &= all(_equal(a, b) for a, b in zip(first, other, strict=True))
        self.walls.append(wall)
        self.cpu.append(cpu)
        self.loads.append(os.getloadavg()[0])
        if on_done is not None:
            for i in range(len(tasks)):
                on_done(i)
        return first

    def close(self) -> None:
        pass


def _equal(a: Any, b: Any) -> bool:
    if isinstance(a, torch.Tensor):
        return isinstance(b, torch.Tensor) and torch.equal(a, b)
    if isinstance(a, (tuple, list)):
        return type(a) is type(b) and len(a) == len(b) and all(map(_equal, a, b))
    if hasattr(a, "shape"):  # numpy
        import numpy as np

        return bool(np.array_equal(a, b))
    return bool(a == b)


def paired(args: argparse.Namespace) -> None:
    """``--paired``: every timed generation flown by all three configurations."""
    cfg = ESConfig(
        init=str(shipped_checkpoint("brnn", "3v1-fan")),
        seed=args.seed,
        threads=1,
        population=args.population,
        episodes=args.episodes,
        generations=1 + args.rounds,
        probe_every=10 * (1 + args.rounds),
        probe_episodes=8,
    )
    load_before = os.getloadavg()
    with tempfile.TemporaryDirectory() as tmp, RayExecutor(workers=2, threads=1) as two:
        two.map(_warm, None, [2.0, 2.0])
        one = RayExecutor(workers=1, threads=1)
        pair = Paired({"single": LocalExecutor(), "ray x1": one, "ray x2": two})
        es_finetune(cfg, load_scenario("3v1-fan"), Path(tmp) / "paired", executor=pair)
    print(f"\n3v1-fan ES, population {args.population} (+1 centre) x {args.episodes} "
          f"episodes, 1 torch thread per process; {args.rounds} generations, each flown by "
          f"all three configurations in turn (order rotated); generation 1 untimed")
    print("| generation | order | single s | ray x1 s | ray x2 s | x1 / single | x2 speed-up "
          "over x1 | CPU s single / x1 (both slices) / x2 (larger slice) |")
    print("|---:|---|---:|---:|---:|---:|---:|---|")
    r1, r2 = [], []
    for g, (w, c) in enumerate(zip(pair.walls, pair.cpu, strict=True), start=2):
        k = (g - 2) % len(CONFIGS)
        order = CONFIGS[k:] + CONFIGS[:k]
        r1.append(w["ray x1"] / w["single"])
        r2.append(w["ray x1"] / w["ray x2"])
        print(f"| {g} | {', '.join(order)} | {w['single']:.2f} | {w['ray x1']:.2f} | "
              f"{w['ray x2']:.2f} | {r1[-1]:.3f} | {r2[-1]:.2f}x | {sum(c['single']):.2f} / "
              f"{sum(c['ray x1']):.2f} / {max(c['ray x2']):.2f} |")
    q1, q2 = statistics.median(r1), statistics.median(r2)
    print(f"ray x1 / single, median over generations of the same work: {q1:.3f}; target "
          f"<= 1.10: {'met' if q1 <= 1.10 else 'NOT met'}")
    print(f"ray x2 speed-up over ray x1, median: {q2:.2f}x; target >= 1.6: "
          f"{'met' if q2 >= 1.6 else 'NOT met'}")
    print(f"the three configurations returned the same results, bit for bit: {pair.same}")
    print(f"load average before {tuple(round(x, 2) for x in load_before)}, 1-minute load as "
          f"each generation ended {', '.join(f'{x:.1f}' for x in pair.loads)}; "
          f"{os.cpu_count()} CPUs")
    if not pair.same:
        sys.exit(1)


def run(cfg: ESConfig, executor: Any, out: Path) -> tuple[list[float], list[dict], dict]:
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
    ap.add_argument("--rounds", type=int, default=3, help="timed generations per configuration")
    ap.add_argument("--population", type=int, default=32)
    ap.add_argument("--episodes", type=int, default=64)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--no-check", action="store_true", help="skip the single-process run")
    ap.add_argument("--paired", action="store_true",
                    help="fly every timed generation on all three configurations (same work)")
    args = ap.parse_args()
    if args.rounds < 1:
        ap.error("--rounds must be at least 1")
    torch.set_num_threads(1)
    if args.paired:
        paired(args)
        return
    # generation 1 (untimed) in this process, then the rounds, each order rotated by one
    plan = ["single"]
    for r in range(args.rounds):
        plan += [CONFIGS[(r + k) % 3] for k in range(3)]
    cfg = ESConfig(
        init=str(shipped_checkpoint("brnn", "3v1-fan")),
        seed=args.seed,
        threads=1,
        population=args.population,
        episodes=args.episodes,
        generations=len(plan),
        probe_every=10 * len(plan),  # probes only before and after: not timed
        probe_episodes=8,
    )
    load_before = os.getloadavg()
    t0 = time.monotonic()
    with tempfile.TemporaryDirectory() as tmp:
        with RayExecutor(workers=2, threads=1) as two:  # one runtime of 2 CPUs for both
            two.map(_warm, None, [2.0, 2.0])  # both workers import torch and swarmctl now
            one = RayExecutor(workers=1, threads=1)  # joins it, one slice per generation
            rot = Rotating({"single": LocalExecutor(), "ray x1": one, "ray x2": two}, plan)
            per_gen, rows, weights = run(cfg, rot, Path(tmp) / "interleaved")
        wall_interleaved = time.monotonic() - t0
        load_mid = os.getloadavg()
        same: bool | None = None
        if not args.no_check:
            _, base_rows, base_w = run(cfg, LocalExecutor(), Path(tmp) / "single")
            same = (
                rows == base_rows
                and weights.keys() == base_w.keys()
                and all(torch.equal(weights[k], base_w[k]) for k in weights)
            )
    load_after = os.getloadavg()

    each: dict[str, list[float]] = {c: [] for c in CONFIGS}
    for g, s in enumerate(per_gen, start=1):  # per_gen[0] is generation 2 = plan[1]
        each[plan[g]].append(s)
    timed = {c: statistics.median(v) for c, v in each.items()}
    # per round: x1 / single and x1 / x2, within the round's three generations
    r_single, r_two = [], []
    for r in range(args.rounds):
        by = {plan[1 + 3 * r + k]: per_gen[3 * r + k] for k in range(3)}
        r_single.append(by["ray x1"] / by["single"])
        r_two.append(by["ray x1"] / by["ray x2"])
    print(
        f"\n3v1-fan ES, population {args.population} (+1 centre) x {args.episodes} episodes, "
        f"1 torch thread per process; {args.rounds} rounds, generations flown in turn "
        f"({', '.join(plan[1:])}); interleaved run {wall_interleaved:.0f} s"
    )
    print("| run | s / generation (median) | generations / min | each (in round order) |")
    print("|---|---:|---:|---|")
    for c in CONFIGS:
        print(f"| {c} | {timed[c]:.2f} | {60 / timed[c]:.2f} | "
              f"{', '.join(f'{x:.1f}' for x in each[c])} |")
    m1 = timed["ray x1"] / timed["single"]
    m2 = timed["ray x1"] / timed["ray x2"]
    q1, q2 = statistics.median(r_single), statistics.median(r_two)
    print(f"ray x1 / single time per generation: {m1:.3f} of the medians, {q1:.3f} median of "
          f"rounds ({', '.join(f'{x:.2f}' for x in r_single)}); target <= 1.10: "
          f"{'met' if max(m1, q1) <= 1.10 else 'NOT met'}")
    print(f"ray x2 speed-up over ray x1: {m2:.2f}x of the medians, {q2:.2f}x median of rounds "
          f"({', '.join(f'{x:.2f}' for x in r_two)}); target >= 1.6: "
          f"{'met' if min(m2, q2) >= 1.6 else 'NOT met'}")
    # CPU seconds per generation: the one task of single and x1, the larger slice of x2
    # (what bounds a generation on two free cores) and the sum of its slices.
    cpu = {c: [] for c in CONFIGS}
    cpu_sum = []
    for g in range(1, len(plan)):
        cpu[plan[g]].append(max(rot.cpu[g]))
        if plan[g] == "ray x2":
            cpu_sum.append(sum(rot.cpu[g]))
    cm = {c: statistics.median(v) for c, v in cpu.items()}
    print(
        f"CPU s per generation (median; a task's process CPU time where it ran): single "
        f"{cm['single']:.2f}, ray x1 {cm['ray x1']:.2f}, ray x2 larger slice "
        f"{cm['ray x2']:.2f} (both slices {statistics.median(cpu_sum):.2f}); share of a CPU "
        f"the generation got (task CPU / generation wall): single "
        f"{cm['single'] / timed['single']:.2f}, ray x1 {cm['ray x1'] / timed['ray x1']:.2f}, "
        f"ray x2 {statistics.median(cpu_sum) / timed['ray x2']:.2f} (of 2)"
    )
    print(
        f"CPU-time bound (a generation on free cores, dispatch not counted): ray x1 / "
        f"single {cm['ray x1'] / cm['single']:.3f}, ray x2 over ray x1 "
        f"{cm['ray x1'] / cm['ray x2']:.2f}x"
    )
    print(f"the interleaved run wrote the same metrics and final weights as a run in this "
          f"process alone: {'not checked' if same is None else same}")
    print(f"load average (1, 5, 15 min) before {tuple(round(x, 2) for x in load_before)}, "
          f"after the interleaved run {tuple(round(x, 2) for x in load_mid)}, at the end "
          f"{tuple(round(x, 2) for x in load_after)}; 1-minute load as each generation ended "
          f"{', '.join(f'{x:.1f}' for x in rot.loads)}; {os.cpu_count()} CPUs")
    if same is False:
        sys.exit(1)


if __name__ == "__main__":
    main()
