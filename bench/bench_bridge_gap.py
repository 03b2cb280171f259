"""The sim-to-bridge gap: seeded engagements through the full MAVLink loop beside the
world model on the same seeds, in one run.

For every seed ``s`` of every scenario:

- ``bridge``: ``MockSitl(seed=s)`` and the bridge over loopback UDP with ``--speedup``:
  telemetry decoded and converted, the policy at 10 Hz, SET_ATTITUDE_TARGET, OFFBOARD,
  capture judged from telemetry; capture time from the engagement start;
- ``world``: ``BatchedWorld(scenario, 1, seed=s)`` stepped directly by the same policy:
  the same first deployment draw, no MAVLink.

Known difference, reported: the mock's world runs from the moment the mock starts, so the
evaders cruise (and the pursuers hold) during discovery and the OFFBOARD switch; the
``head start`` column is that time, in simulated seconds. Noise draws differ after it.

Goal (issue 4): success within 3 points, mean capture time within 5 %.

Usage: ``.venv/bin/python bench/bench_bridge_gap.py [--episodes 100] [--speedup 4]
[--scenarios 3v1-fan,3v1-triangle,5v2] [--policy heuristic] [--workers 1]``
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import multiprocessing as mp
import time
from pathlib import Path
from typing import Any

import torch

from policy.evaluate import mean_ci95, wilson_interval
from policy.registry import resolve_policy
from swarmcore.scenario import load_scenario
from swarmcore.world import BatchedWorld, Outcome
from swarmctl.embedded import fly_embedded
from swarmctl.engagement import EngagementConfig


def _bridge_episode(args: tuple[str, str, int, float]) -> dict[str, Any]:
    name, policy_spec, seed, speedup = args
    torch.set_num_threads(1)
    sc = load_scenario(name)
    head: dict[str, float] = {}
    holder: dict[str, Any] = {}

    def start(bridge: Any, sitl: Any) -> None:
        holder["sitl"] = sitl

    def on_event(ev: Any) -> None:
        if ev.kind == "engaged" and "sitl" in holder:
            head["s"] = holder["sitl"].sim_time_s

    res = asyncio.run(
        fly_embedded(
            sc,
            resolve_policy(policy_spec, sc),
            seed=seed,
            speedup=speedup,
            config=EngagementConfig(),
            on_start=start,
            on_event=on_event,
        )
    )
    times = [e["captured_at_s"] for e in res.evaders]
    return {
        "seed": seed,
        "outcome": res.outcome,
        "capture_time_s": max(times) if res.outcome == "captured" else None,  # type: ignore[type-var]
        "head_start_s": head.get("s", math.nan),
        "misses": res.loop.get("deadline_misses", 0),
        "ticks": res.loop.get("ticks", 0),
        "reason": res.reason,
    }


def _world_episode(name: str, policy_spec: str, seed: int) -> dict[str, Any]:
    sc = load_scenario(name)
    pol = resolve_policy(policy_spec, sc)
    world = BatchedWorld(sc, 1, seed=seed)
    with torch.inference_mode():
        while bool(world.running[0]):
            world.step(pol.act(world.team_state()))
    out = Outcome(int(world.outcome[0])).name.lower()
    t = float(world.capture_time_s()[0])
    return {"seed": seed, "outcome": out, "capture_time_s": t if math.isfinite(t) else None}


def _summary(rows: list[dict[str, Any]]) -> tuple[float, tuple[float, float], float | None, int]:
    n = len(rows)
    wins = sum(r["outcome"] == "captured" for r in rows)
    lo, hi = wilson_interval(wins, n)
    ct, _ = mean_ci95([r["capture_time_s"] for r in rows if r["capture_time_s"] is not None])
    return wins / n if n else math.nan, (lo, hi), ct, n


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--speedup", type=float, default=4.0)
    ap.add_argument("--scenarios", default="3v1-fan,3v1-triangle,5v2")
    ap.add_argument("--policy", default="heuristic")
    ap.add_argument("--seed", type=int, default=0, help="first seed")
    ap.add_argument("--workers", type=int, default=1, help="engagements flown in parallel")
    ap.add_argument("--json", type=Path, default=None, help="write every episode, both paths, here")
    args = ap.parse_args()
    dump: dict[str, Any] = {"args": vars(args) | {"json": str(args.json)}, "scenarios": {}}
    torch.set_num_threads(1)
    seeds = list(range(args.seed, args.seed + args.episodes))
    print(
        f"policy {args.policy}, {args.episodes} seeds from {args.seed}, speedup "
        f"{args.speedup}, {args.workers} worker(s)"
    )
    print(
        f"{'scenario':<14} {'path':<7} {'n':>4} {'success':>8} {'95 % CI':>14} "
        f"{'capture s':>10} {'agree':>6} {'head s':>7} {'miss/tick':>9}"
    )
    for name in args.scenarios.split(","):
        t0 = time.perf_counter()
        world = [_world_episode(name, args.policy, s) for s in seeds]
        jobs = [(name, args.policy, s, args.speedup) for s in seeds]
        bridge: list[dict[str, Any]] = []
        with mp.get_context("spawn").Pool(args.workers) as pool:
            for r in pool.imap(_bridge_episode, jobs):
                bridge.append(r)
                if len(bridge) % 10 == 0:
                    print(
                        f"  {name}: {len(bridge)}/{len(jobs)} engagements, "
                        f"{time.perf_counter() - t0:.0f} s",
                        flush=True,
                    )
        dump["scenarios"][name] = {"world": world, "bridge": bridge}
        agree = sum(b["outcome"] == w["outcome"] for b, w in zip(bridge, world, strict=True))
        for label, rows in (("world", world), ("bridge", bridge)):
            sr, (lo, hi), ct, n = _summary(rows)
            extra = ""
            if label == "bridge":
                heads = [r["head_start_s"] for r in rows if math.isfinite(r["head_start_s"])]
                head = sum(heads) / len(heads) if heads else math.nan
                ticks = sum(r["ticks"] for r in rows) or 1
                extra = f"{agree:>6} {head:>7.2f} {sum(r['misses'] for r in rows) / ticks:>7.4f}"
            print(
                f"{name:<14} {label:<7} {n:>4} {100 * sr:>7.1f}% "
                f"{f'{100 * lo:.1f}-{100 * hi:.1f}':>14} "
                f"{ct if ct is not None else math.nan:>10.1f} {extra}",
                flush=True,
            )
        sr_w, _, ct_w, _ = _summary(world)
        sr_b, _, ct_b, _ = _summary(bridge)
        gap_ct = 100 * (ct_b - ct_w) / ct_w if ct_w and ct_b else math.nan
        aborted = [r for r in bridge if r["outcome"] == "aborted"]
        print(
            f"{name:<14} gap: success {100 * (sr_b - sr_w):+.1f} points, capture time "
            f"{gap_ct:+.1f} %, {len(aborted)} aborted, {time.perf_counter() - t0:.0f} s wall",
            flush=True,
        )
        for r in aborted[:3]:
            print(f"    aborted seed {r['seed']}: {r['reason']}")
        if args.json is not None:
            args.json.write_text(json.dumps(dump, indent=1))


if __name__ == "__main__":
    main()
