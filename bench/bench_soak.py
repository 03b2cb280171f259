"""Soak: simulated engagements back to back in one serve-like process, for a duration.

The process is what ``swarmctl serve`` runs: a control plane (real uvicorn on a free
loopback port, bearer token), an engagement host with the embedded-mock launcher, and a
client that starts each engagement over REST (``POST /engagements``), polls
``GET /status`` until it is finished, and starts the next (seed i). Printed: resident
memory (VmRSS) after the first engagement (the warm baseline) and at the end, its growth,
engagements started and resolved (each must end as captured, escaped or timeout; an
engagement still flying or lost counts as unresolved), outcomes, deadline misses per tick.

    .venv/bin/python bench/bench_soak.py --sim-s 3600 --speedup 8

``--sim-s`` runs until the engagements' simulated time adds up to that much (the issue's
"one hour of simulated engagements"); ``--duration-s`` bounds the wall time instead.
"""

from __future__ import annotations

import argparse
import asyncio
import gc
import math
import sys
import time
from collections import Counter
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

TOKEN = "soak-token"


def rss_mib() -> float:
    with open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    return float("nan")


async def soak(args: argparse.Namespace) -> int:
    import httpx
    import torch

    torch.set_num_threads(1)
    from swarmcore import load_scenario
    from swarmctl.api.host import EngagementHost
    from swarmctl.api.launchers import embedded_launcher
    from swarmctl.api.plane import ControlPlane, ControlPlaneConfig
    from swarmctl.engagement import EngagementConfig
    from swarmctl.hotswap import builtin_record

    sc = load_scenario(args.scenario)
    host = EngagementHost(
        sc, launcher=embedded_launcher(speedup=args.speedup, config=EngagementConfig())
    )
    cfg = ControlPlaneConfig(api_port=0, token=TOKEN)
    auth = {"authorization": f"Bearer {TOKEN}"}
    outcomes: Counter[str] = Counter()
    started = resolved = 0
    misses = ticks = 0
    sim_s = 0.0
    rss_warm = None
    rss_samples: list[tuple[float, float]] = []
    t0 = time.monotonic()
    plane = ControlPlane(host, builtin_record(args.policy, sc), cfg)
    async with plane:
        client = httpx.AsyncClient(base_url=plane.url or "", timeout=30)
        async with client:
            while time.monotonic() - t0 < args.duration_s and sim_s < args.sim_s:
                r = await client.post("/engagements", json={"seed": started}, headers=auth)
                if r.status_code != 202:
                    print(f"start refused: {r.status_code} {r.text[:200]}", flush=True)
                    break
                started += 1
                limit = time.monotonic() + sc.timing.max_time_s / args.speedup + 60.0
                status: dict[str, Any] = {}
                while time.monotonic() < limit:
                    await asyncio.sleep(0.2)
                    status = (await client.get("/status")).json()
                    if status["engagement"]["state"] == "finished":
                        break
                eng = status.get("engagement", {})
                if eng.get("state") == "finished" and eng.get("outcome") in (
                    "captured",
                    "escaped",
                    "timeout",
                ):
                    resolved += 1
                outcomes[str(eng.get("outcome"))] += 1
                sim_s += float(eng.get("t_engagement_s") or 0.0)
                loop = status.get("loop") or {}
                misses += int(loop.get("deadline_misses") or 0)
                ticks += int(loop.get("ticks") or 0)
                gc.collect()
                rss = rss_mib()
                rss_samples.append((time.monotonic() - t0, rss))
                if rss_warm is None:
                    rss_warm = rss
                if started % 5 == 0:
                    print(
                        f"  {time.monotonic() - t0:6.0f} s: {started} engagements, "
                        f"{sim_s:.0f} simulated s, RSS {rss:.1f} MiB",
                        flush=True,
                    )
    rss_end = rss_samples[-1][1] if rss_samples else float("nan")
    warm = rss_warm if rss_warm is not None else float("nan")
    print()
    print(f"scenario {sc.label}, policy {args.policy}, speedup {args.speedup}")
    print(
        f"wall {time.monotonic() - t0:.0f} s, simulated engagement time {sim_s:.0f} s, "
        f"engagements started {started}, resolved {resolved}"
    )
    print(f"outcomes: {dict(outcomes)}")
    print(f"deadline misses: {misses} of {ticks} ticks ({misses / max(ticks, 1) * 100:.2f} %)")
    print(
        f"RSS after the first engagement {warm:.1f} MiB, at the end {rss_end:.1f} MiB: "
        f"growth {(rss_end - warm) / warm * 100:+.1f} %"
    )
    if len(rss_samples) >= 4:
        half = len(rss_samples) // 2
        a = sum(r for _, r in rss_samples[1:half]) / max(half - 1, 1)
        b = sum(r for _, r in rss_samples[half:]) / (len(rss_samples) - half)
        print(f"RSS mean, first half {a:.1f} MiB, second half {b:.1f} MiB")
    return 0 if resolved == started else 1


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--duration-s", type=float, default=float("inf"), help="wall seconds, at most")
    ap.add_argument(
        "--sim-s", type=float, default=float("inf"), help="simulated engagement seconds to fly"
    )
    ap.add_argument("--scenario", default="3v1-triangle")
    ap.add_argument("--policy", default="heuristic", help="heuristic, brnn, a checkpoint")
    ap.add_argument("--speedup", type=float, default=10.0)
    args = ap.parse_args()
    if not (math.isfinite(args.duration_s) or math.isfinite(args.sim_s)):
        ap.error("give --sim-s (simulated seconds) or --duration-s (wall seconds)")
    if not 0 < args.speedup <= 15:
        ap.error("--speedup must be in (0, 15]")
    raise SystemExit(asyncio.run(soak(args)))


if __name__ == "__main__":
    main()
