"""Hot swaps under load: the 10 Hz control loop of a 5v2 engagement with and without a
stream of REST policy uploads, same machine, same run.

Two engagements against the embedded mock SITL, real time (speedup 1), each measured
over ``--ticks`` engaged ticks from its first upload on: the baseline receives one
upload and keeps it; the other receives ``--swaps`` uploads over HTTP (each validated in
a worker thread, trial inference included, then flown from the next tick). Printed per
run: deadline misses, tick latency p50/p99, wake-up jitter p99 and the upload round
trip; then the swap run's figures as a ratio of the baseline's.

Usage: ``.venv/bin/python bench/bench_hotswap.py [--swaps 100] [--ticks 150]``
"""

from __future__ import annotations

import argparse
import asyncio
import json
import time
from typing import Any

import httpx
import torch
from safetensors.torch import save as st_save

from policy.checkpoint import CHECKPOINT_FORMAT
from policy.ddpg import make_networks
from policy.learned import action_meta
from policy.obs import ObsSpec
from swarmcore.scenario import Scenario, load_scenario
from swarmctl.api.host import EngagementHost
from swarmctl.api.launchers import embedded_launcher
from swarmctl.api.plane import ControlPlane, ControlPlaneConfig
from swarmctl.hotswap import builtin_record

HEADERS = {"content-type": "application/octet-stream", "authorization": "Bearer bench"}


def checkpoint(sc: Scenario, seed: int, hidden: int = 64) -> bytes:
    """A BRNN actor of the shipped size with seeded random weights."""
    spec = ObsSpec.from_scenario(sc)
    torch.manual_seed(seed)
    actor, _ = make_networks("brnn", sc.n_pursuers, spec.n_features, hidden)
    meta = {
        "format": CHECKPOINT_FORMAT, "algo": "brnn",
        "architecture": {"n_features": spec.n_features, "hidden": hidden},
        "observation": spec.to_meta(), "action": action_meta(sc, "thrust"),
        "teams": {"pursuers": sc.n_pursuers, "evaders": sc.n_evaders},
        "scenario": {"name": sc.name, "version": sc.version, "dt_s": sc.timing.dt_s},
        "training": {}, "git_commit": "bench", "evaluation": {},
    }
    tensors = {f"actor.{k}": v.detach().clone() for k, v in actor.state_dict().items()}
    return st_save(tensors, metadata={"swarmctl": json.dumps(meta)})


async def one_run(sc: Scenario, n_swaps: int, n_ticks: int, datas: list[bytes]) -> dict[str, Any]:
    host = EngagementHost(sc, launcher=embedded_launcher(speedup=1.0))
    cfg = ControlPlaneConfig(api_port=0, token="bench")
    upload_s: list[float] = []
    async with ControlPlane(host, builtin_record("heuristic", sc), cfg) as plane, httpx.AsyncClient(
        base_url=plane.url, timeout=30
    ) as c:
        await c.post("/engagements", headers=HEADERS)
        while host.state != "running":
            await asyncio.sleep(0.05)
        ctl = host.controller()
        assert ctl is not None
        for k in range(n_swaps):
            t = time.perf_counter()
            r = await c.put("/policy", content=datas[k % len(datas)], headers=HEADERS)
            upload_s.append(time.perf_counter() - t)
            if r.status_code != 200:
                raise SystemExit(f"upload {k} refused: {r.text}")
            tick = r.json()["history"][-1]["tick"]
            while ctl.stats.ticks <= tick:
                await asyncio.sleep(0.005)
            if k == 0:  # measure from the first BRNN tick on
                ctl.stats.latency_ms.clear()
                ctl.stats.jitter_ms.clear()
                misses0, ticks0 = ctl.stats.deadline_misses, ctl.stats.ticks
        while ctl.stats.ticks - ticks0 < n_ticks:
            await asyncio.sleep(0.05)
        s = ctl.stats.summary()
        out = {
            "ticks": ctl.stats.ticks - ticks0,
            "misses": ctl.stats.deadline_misses - misses0,
            "lat_p50": s["latency_ms_p50"], "lat_p99": s["latency_ms_p99"],
            "jit_p99": s["jitter_ms_p99"], "policy_errors": s["policy_errors"],
            "swaps": len(plane.policies.history),
            "upload_ms_p50": 1e3 * sorted(upload_s)[len(upload_s) // 2] if upload_s else None,
        }
        await c.post("/engagements/current/stop", headers=HEADERS)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--swaps", type=int, default=100)
    ap.add_argument("--ticks", type=int, default=150)
    args = ap.parse_args()
    torch.set_num_threads(1)
    sc = load_scenario("5v2")
    datas = [checkpoint(sc, s) for s in range(4)]
    # The baseline flies a BRNN too (one upload, then none), so the rows differ by swaps only.
    base = asyncio.run(one_run(sc, 1, args.ticks, datas))
    swap = asyncio.run(one_run(sc, args.swaps, args.ticks, datas))
    print(f"5v2 at 10 Hz, speedup 1, {args.ticks}+ engaged ticks per run")
    print(f"{'run':<10}{'ticks':>7}{'swaps':>7}{'misses':>8}{'lat p50':>9}{'lat p99':>9}"
          f"{'jit p99':>9}{'upload p50':>12}")
    for name, r in (("baseline", base), ("swaps", swap)):
        up = f"{r['upload_ms_p50']:.1f} ms" if r["upload_ms_p50"] is not None else "-"
        print(f"{name:<10}{r['ticks']:>7}{r['swaps']:>7}{r['misses']:>8}{r['lat_p50']:>9.2f}"
              f"{r['lat_p99']:>9.2f}{r['jit_p99']:>9.2f}{up:>12}")
    print(f"ratio swaps/baseline: latency p99 {swap['lat_p99'] / base['lat_p99']:.2f}x, "
          f"jitter p99 {swap['jit_p99'] / max(base['jit_p99'], 1e-9):.2f}x")


if __name__ == "__main__":
    main()
