"""Success rate and capture time under injected faults, through the full MAVLink loop.

Every engagement is a real one: the bridge (links, registry, telemetry, controller,
safety layer) against a fresh embedded mock SITL on loopback, with the mock's
``FaultConfig``: packet loss (each direction), one-way latency, and one pursuer's link
dead for good from t = 10 s of the engagement. The fault-free cell is the baseline of
the same run; every other cell is printed with its difference from it.

    .venv/bin/python bench/bench_faults.py --scenario 3v1-triangle --n 20 --jobs 2

Cells: ``base`` (no fault), ``loss10``, ``loss30`` (% datagrams lost each way),
``lat100``, ``lat300`` (ms one way, ±10 % jitter), ``lost10`` (pursuer 1 dead from
t = 10 s). Seeds 0..n-1, the same for every cell and policy.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from policy.evaluate import wilson_interval

CELLS: dict[str, dict[str, Any]] = {
    "base": {},
    "loss10": {"loss_pct": 10.0},
    "loss30": {"loss_pct": 30.0},
    "lat100": {"latency_ms": 100.0, "jitter_ms": 10.0},
    "lat300": {"latency_ms": 300.0, "jitter_ms": 30.0},
    "lost10": {"lost_at_s": 10.0},
}


def _one(job: tuple[str, str, str, int, float]) -> dict[str, Any]:
    """One engagement in this worker process."""
    import torch

    torch.set_num_threads(1)
    from policy.registry import resolve_policy
    from sitl_mock.mavlink.faults import FaultConfig, KillWindow
    from swarmcore.scenario import load_scenario
    from swarmctl.embedded import fly_embedded

    scenario_name, policy_spec, cell, seed, speedup = job
    sc = load_scenario(scenario_name)
    spec = dict(CELLS[cell])
    lost_at = spec.pop("lost_at_s", None)
    faults = None
    if spec:
        faults = FaultConfig(**spec, seed=seed)
    if lost_at is not None:
        # An injector from the start (a window far away), the real one added at engage.
        faults = FaultConfig(kill=(KillWindow(system_id=1, start_s=1e9),), seed=seed)

    tasks: list[asyncio.Task[None]] = []

    def start(bridge: Any, sitl: Any) -> None:
        # Not awaited by fly_embedded (it returns None): the task waits for the engagement.
        if lost_at is None:
            return

        async def kill_later() -> None:
            ctl = bridge.controller
            while not ctl.engaged:
                await asyncio.sleep(0.01)
            sitl.faults.add_kill(KillWindow(system_id=1, start_s=sitl.sim_time_s + lost_at))

        tasks.append(asyncio.get_running_loop().create_task(kill_later()))

    t0 = time.perf_counter()
    res = asyncio.run(
        fly_embedded(
            sc,
            resolve_policy(policy_spec, sc),
            seed=seed,
            speedup=speedup,
            faults=faults,
            on_start=start,
        )
    )
    caps = [e["captured_at_s"] for e in res.evaders]
    return {
        "policy": policy_spec,
        "cell": cell,
        "seed": seed,
        "outcome": res.outcome,
        "reason": res.reason,
        "capture_time_s": max(caps) if res.outcome == "captured" else None,
        "duration_s": res.duration_s,
        "wall_s": time.perf_counter() - t0,
        "deadline_misses": res.loop.get("deadline_misses", 0),
        "ticks": res.loop.get("ticks", 0),
        "stale_events": sum(1 for e in res.events if e.kind == "stale"),
        "released": len(res.released),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--scenario", default="3v1-triangle")
    ap.add_argument("--policies", default="brnn,heuristic")
    ap.add_argument("--cells", default=",".join(CELLS))
    ap.add_argument("--n", type=int, default=20, help="engagements per cell and policy")
    ap.add_argument("--speedup", type=float, default=5.0, help="simulated-time factor (<= 10)")
    ap.add_argument("--jobs", type=int, default=max(1, (os.cpu_count() or 2) // 2))
    ap.add_argument("--json", type=Path, default=None, help="write every engagement here")
    args = ap.parse_args()
    if not 0 < args.speedup <= 10:
        ap.error("--speedup must be in (0, 10]: the mock keeps its stream rates up to 15x")
    cells = [c for c in args.cells.split(",") if c]
    for c in cells:
        if c not in CELLS:
            ap.error(f"unknown cell {c!r}; known: {', '.join(CELLS)}")
    policies = [p for p in args.policies.split(",") if p]
    from policy.learned import shipped_checkpoint

    for p in policies:
        if p in ("brnn", "maddpg") and shipped_checkpoint(p, args.scenario) is None:
            ap.error(f"no shipped {p} checkpoint for {args.scenario}")
    jobs = [
        (args.scenario, p, c, s, args.speedup)
        for p in policies
        for c in cells
        for s in range(args.n)
    ]
    print(
        f"{len(jobs)} engagements: {args.scenario}, policies {policies}, cells {cells}, "
        f"n={args.n}, speedup {args.speedup}, {args.jobs} worker process(es)",
        flush=True,
    )
    t0 = time.perf_counter()
    rows: list[dict[str, Any]] = []
    with ProcessPoolExecutor(max_workers=args.jobs) as pool:
        for i, r in enumerate(pool.map(_one, jobs), 1):
            rows.append(r)
            if i % 10 == 0 or i == len(jobs):
                print(f"  {i}/{len(jobs)} done, {time.perf_counter() - t0:.0f} s", flush=True)
    if args.json is not None:
        args.json.write_text(json.dumps(rows, indent=1))

    print()
    print(
        f"{'policy':10} {'cell':7} {'n':>3} {'success':>8} {'95% CI':>13} {'d vs base':>9} "
        f"{'capture s':>9} {'aborted':>7} {'stale ev':>8} {'misses/tick':>11}"
    )
    for p in policies:
        base_rate = None
        for c in cells:
            rs = [r for r in rows if r["policy"] == p and r["cell"] == c]
            n = len(rs)
            k = sum(r["outcome"] == "captured" for r in rs)
            lo, hi = wilson_interval(k, n) if n else (math.nan, math.nan)
            rate = k / n if n else math.nan
            if c == "base":
                base_rate = rate
            delta = (rate - base_rate) * 100 if base_rate is not None else math.nan
            ct = [r["capture_time_s"] for r in rs if r["capture_time_s"] is not None]
            mean_ct = sum(ct) / len(ct) if ct else math.nan
            aborted = sum(r["outcome"] == "aborted" for r in rs)
            stale = sum(r["stale_events"] for r in rs)
            ticks = sum(r["ticks"] for r in rs) or 1
            misses = sum(r["deadline_misses"] for r in rs) / ticks
            print(
                f"{p:10} {c:7} {n:3d} {rate * 100:7.1f}% [{lo * 100:4.0f},{hi * 100:4.0f}]% "
                f"{delta:+8.1f}p {mean_ct:9.1f} {aborted:7d} {stale:8d} {misses:11.3f}"
            )
    print(f"\nwall {time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
