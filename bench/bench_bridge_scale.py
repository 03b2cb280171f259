"""Control-loop scale: tick latency p50/p99 and deadline misses at 10 Hz for large fleets.

Two measurements per fleet size, in one run:

- ``mock``: the full loop against the mock SITL running in another process (the other
  core): real UDP, every pursuer a MAVLink system streaming telemetry, the bridge
  decoding it, running the policy and sending one SET_ATTITUDE_TARGET per pursuer per
  tick. MAVLink has 254 system ids and the mock numbers targets from 101, so one mock
  network holds at most 100 pursuers.
- ``bridge``: the bridge alone with synthetic telemetry and real sends to a loopback sink
  (the tick's own cost, for fleets no single MAVLink network can hold).

The scenario is 5v2 with ``teams.pursuers`` replaced (a custom scenario TOML, written to a
temporary directory). Latency = snapshot to last send, wall clock.

``--compare`` adds, per fleet size, a ``bridge`` row with the old encoder
(``Controller.fast_encode = False``: a pymavlink message object and ``pack`` per pursuer)
between two with the fast one (a shared host's load drifts): the same-run baseline of
``swarmctl.fast_encode``.
``--bridge-only`` leaves out the mock rows (no second process).

Usage: ``.venv/bin/python bench/bench_bridge_scale.py [--sizes 7,50,200] [--seconds 15]
[--compare] [--bridge-only]``
"""

from __future__ import annotations

import argparse
import asyncio
import multiprocessing as mp
import socket
import tempfile
from pathlib import Path
from typing import Any

import torch

from policy.registry import resolve_policy
from swarmcore.clock import ScaledClock
from swarmcore.scenario import Scenario, load_scenario
from swarmctl.bridge import Bridge
from swarmctl.engagement import EngagementConfig, run_engagement
from swarmctl.registry import Vehicle

MOCK_MAX_PURSUERS = 100


def _scenario(n: int, seconds: float, tmp: Path) -> Path:
    base = load_scenario("5v2")
    text = base.to_toml()
    text = text.replace("pursuers = 5", f"pursuers = {n}", 1)
    text = text.replace(f"max_time_s = {base.timing.max_time_s!r}", f"max_time_s = {seconds!r}")
    text = text.replace('name = "5v2"', f'name = "5v2-x{n}"', 1)
    path = tmp / f"5v2-x{n}.toml"
    path.write_text(text, encoding="utf-8")
    return path


def _run_mock(path: str, port: int, seconds: float) -> None:
    torch.set_num_threads(1)
    from sitl_mock.mavlink import MockSitl

    sc = load_scenario(path)

    async def main() -> None:
        async with MockSitl(sc, seed=0, gcs=("127.0.0.1", port)):
            await asyncio.sleep(seconds)

    asyncio.run(main())


async def _with_mock(sc: Scenario, path: Path, seconds: float) -> dict[str, Any]:
    bridge = Bridge(
        sc, ["udpin:127.0.0.1:0"], resolve_policy("heuristic", sc), clock=ScaledClock(1.0)
    )
    async with bridge:
        port = bridge.links[0].local_address[1]  # type: ignore[index]
        proc = mp.get_context("spawn").Process(
            target=_run_mock, args=(str(path), port, seconds + 30.0)
        )
        proc.start()
        try:
            cfg = EngagementConfig(discover_timeout_s=30.0, position_timeout_s=10.0)
            result = await run_engagement(bridge, cfg)
        finally:
            proc.terminate()
            proc.join(5)
    out = dict(result.loop)
    out["outcome"] = result.outcome
    out["received"] = sum(v["received"] for v in result.links.values())
    return out


async def _bridge_only(sc: Scenario, seconds: float, fast: bool = True) -> dict[str, Any]:
    sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sink.bind(("127.0.0.1", 0))
    sink.setblocking(False)
    port = sink.getsockname()[1]
    # Past 100 pursuers the targets cannot start at 101: number them after the pursuers.
    n_p, n_e = sc.n_pursuers, sc.n_evaders
    bridge = Bridge(
        sc,
        [f"udpout:127.0.0.1:{port}"],
        resolve_policy("heuristic", sc),
        clock=ScaledClock(1.0),
        pursuer_ids=list(range(1, n_p + 1)),
        target_ids=list(range(n_p + 1, n_p + 1 + n_e)) if n_p > 100 else None,
    )

    async def drain() -> None:
        loop = asyncio.get_running_loop()
        while True:
            await loop.sock_recv(sink, 4096)

    async with bridge:
        link = bridge.links[0]
        tel, reg, ctl = bridge.telemetry, bridge.registry, bridge.controller
        from swarmctl.autopilots import Px4

        for i, s in enumerate(bridge.pursuer_ids):
            reg.vehicles[s] = Vehicle(s, 1, "pursuer", link, ("127.0.0.1", port), Px4(), 12)
            tel.pos_enu_m[0][i] = (10.0 * (i % 20), 10.0 * (i // 20), 120.0)
        tel.pos_enu_m[1][:] = ((0.0, 300.0, 120.0), (200.0, -300.0, 110.0))[: len(tel.target_ids)]
        drainer = asyncio.create_task(drain())

        async def keep_fresh() -> None:
            while True:
                now = bridge.clock.now()
                tel.t_pos_s[0][:] = now
                tel.t_pos_s[1][:] = now
                await asyncio.sleep(0.05)

        fresher = asyncio.create_task(keep_fresh())
        ctl.fast_encode = fast
        ctl.start_streaming(*bridge.pursuer_ids)
        for s in bridge.pursuer_ids:
            ctl.include(s)
        ctl.engage()
        await asyncio.sleep(seconds)
        fresher.cancel()
        drainer.cancel()
    sink.close()
    return dict(ctl.stats.summary())


def _row(label: str, n: int, s: dict[str, Any]) -> str:
    return (
        f"{label:<7} {n:>5} {s['ticks']:>6} {s['latency_ms_p50']:>9.2f} "
        f"{s['latency_ms_p99']:>9.2f} {s.get('cpu_ms_p50') or 0:>9.2f} "
        f"{s.get('jitter_ms_p99') or 0:>9.2f} "
        f"{s['deadline_misses']:>6}  {s.get('outcome', '')}"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="7,50,100,200")
    ap.add_argument("--seconds", type=float, default=15.0)
    ap.add_argument("--compare", action="store_true", help="a row with the old encoder too")
    ap.add_argument("--bridge-only", action="store_true", help="no mock rows")
    args = ap.parse_args()
    torch.set_num_threads(1)
    sizes = [int(x) for x in args.sizes.split(",")]
    print(
        f"10 Hz control loop, heuristic policy, {args.seconds:.0f} s per row; latency = "
        "snapshot to last send (wall ms; cpu: the tick's thread CPU time)"
    )
    print(
        f"{'mode':<7} {'fleet':>5} {'ticks':>6} {'p50 ms':>9} {'p99 ms':>9} {'cpu p50':>9} "
        f"{'jit99 ms':>9} "
        f"{'misses':>6}"
    )
    with tempfile.TemporaryDirectory() as tmp:
        for n in sizes:
            path = _scenario(n, args.seconds, Path(tmp))
            sc = load_scenario(path)
            s = asyncio.run(_bridge_only(sc, args.seconds))
            print(_row("bridge", n, s) + " (fast encoder)", flush=True)
            if args.compare:
                s = asyncio.run(_bridge_only(sc, args.seconds, fast=False))
                print(_row("bridge", n, s) + " (old encoder: pymavlink pack)", flush=True)
                s = asyncio.run(_bridge_only(sc, args.seconds))
                print(_row("bridge", n, s) + " (fast encoder again)", flush=True)
            if args.bridge_only:
                continue
            if n <= MOCK_MAX_PURSUERS:
                s = asyncio.run(_with_mock(sc, path, args.seconds))
                print(_row("mock", n, s) + f" ({s['received']} msgs received)", flush=True)
            else:
                print(
                    f"mock    {n:>5}  (skipped: one MAVLink network holds at most "
                    f"{MOCK_MAX_PURSUERS} mock pursuers)",
                    flush=True,
                )


if __name__ == "__main__":
    main()
