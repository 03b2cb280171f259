"""The web view's cost to the control loop: a 5v2 engagement's tick with and without a
connected viewer, alternating windows of the same run.

A control plane (real uvicorn) flies 5v2 against the embedded mock SITL in real time
(speedup 1, 10 Hz). The run is a sequence of windows of ``--window-ticks`` engaged
ticks, in pairs whose order alternates (off-on, on-off, ...): in an "on" window a
viewer in a separate process reads ``/web/stream`` (server-sent events: the feed builds
and serialises a frame at its rate and hands it to the viewer); in an "off" window
nobody is connected (the tick still hands the feed its snapshot: that hook is always
there). An engagement that ends mid-window is replaced by a new one and the window is
flown again.

Printed per window: the controller's own tick latency p99 (``stats.latency_ms``), the
whole tick's p99 including its listeners (the web feed's hook among them: the bench
times ``Controller.tick`` from outside), the wake-up jitter p99 (what a frame built on
the same event loop would delay), deadline misses, and in "on" windows the frames the
viewer got. Then the pooled figures of each arm and the ratio on/off.

Usage: ``.venv/bin/python bench/bench_web_view.py [--pairs 4] [--window-ticks 200]
[--rate-hz 5]``
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import statistics
import sys
import time
from collections.abc import AsyncIterator

import numpy as np
import torch

from swarmcore.scenario import load_scenario
from swarmctl.api.host import EngagementHost
from swarmctl.api.launchers import embedded_launcher
from swarmctl.api.models import StartEngagement
from swarmctl.api.plane import ControlPlane, ControlPlaneConfig
from swarmctl.controller import Controller
from swarmctl.hotswap import builtin_record

# The viewer: reads the stream as a browser's EventSource would, in its own process.
VIEWER = r"""
import sys, httpx
n = 0
with httpx.stream("GET", sys.argv[1] + "/web/stream", timeout=None) as r:
    for line in r.iter_lines():
        if line.startswith("data: "):
            n += 1
            if n == 1:
                print("ready", flush=True)
            print(n, flush=True)
"""


def p99(xs: list[float]) -> float:
    return float(np.percentile(xs, 99)) if xs else float("nan")


class TickTimer:
    """Times the whole ``Controller.tick`` (listeners included) from outside."""

    def __init__(self, ctl: Controller) -> None:
        self.ms: list[float] = []
        inner = ctl.tick

        def timed() -> None:
            t = time.perf_counter()
            inner()
            self.ms.append((time.perf_counter() - t) * 1e3)

        ctl.tick = timed  # type: ignore[method-assign]


@contextlib.asynccontextmanager
async def viewer(url: str) -> AsyncIterator[dict[str, int]]:
    proc = await asyncio.create_subprocess_exec(
        sys.executable, "-c", VIEWER, url, stdout=asyncio.subprocess.PIPE
    )
    got = {"frames": 0}
    assert proc.stdout is not None
    line = await asyncio.wait_for(proc.stdout.readline(), 60)
    if line.strip() != b"ready":
        raise RuntimeError(f"the viewer did not start: {line!r}")

    async def count() -> None:
        assert proc.stdout is not None
        async for ln in proc.stdout:
            if ln.strip().isdigit():
                got["frames"] = int(ln)

    task = asyncio.create_task(count())
    try:
        yield got
    finally:
        proc.terminate()
        await proc.wait()
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task


async def main(args: argparse.Namespace) -> None:
    sc = load_scenario("5v2")
    host = EngagementHost(sc, launcher=embedded_launcher(speedup=1.0))
    cfg = ControlPlaneConfig(api_port=0, token="bench")
    order = []
    for k in range(args.pairs):
        order += [False, True] if k % 2 == 0 else [True, False]
    arms: dict[bool, dict[str, list[float]]] = {
        on: {"lat": [], "full": [], "jit": [], "p99": []} for on in (False, True)
    }
    misses = {False: 0, True: 0}
    frames_s: list[float] = []
    seed = 0
    timers: dict[int, TickTimer] = {}
    async with ControlPlane(host, builtin_record("heuristic", sc), cfg) as plane:
        assert plane.url is not None
        assert plane.server is not None
        feed = plane.server.config.app.state.web
        feed.rate_hz = args.rate_hz

        async def running_controller() -> Controller:
            nonlocal seed
            while True:
                ctl = host.controller()
                if host.state == "running" and ctl is not None and ctl.engaged:
                    if id(ctl) not in timers:
                        timers[id(ctl)] = TickTimer(ctl)
                    return ctl
                if not host.flying:
                    seed += 1
                    await host.start(StartEngagement(seed=seed), plane.policies)
                await asyncio.sleep(0.1)

        i = 0
        while i < len(order):
            on = order[i]
            ctl = await running_controller()
            timer = timers[id(ctl)]
            async with contextlib.AsyncExitStack() as stack:
                got = await stack.enter_async_context(viewer(plane.url)) if on else None
                st = ctl.stats
                t0, m0, f0 = st.ticks, st.deadline_misses, len(timer.ms)
                w0 = time.perf_counter()
                frames0 = got["frames"] if got else 0
                while st.ticks < t0 + args.window_ticks and host.controller() is ctl:
                    await asyncio.sleep(0.1)
                wall = time.perf_counter() - w0
                frames = (got["frames"] - frames0) if got else 0
            if host.controller() is not ctl:
                outcome = host.result.outcome if host.result else "?"
                print(f"  window {i}: the engagement ended ({outcome}); again", flush=True)
                continue
            n = st.ticks - t0
            lat = list(st.latency_ms)[-n:]
            jit = list(st.jitter_ms)[-n:]
            full = timer.ms[f0 : f0 + n]
            a = arms[on]
            a["lat"] += lat
            a["jit"] += jit
            a["full"] += full
            a["p99"].append(p99(full))
            misses[on] += st.deadline_misses - m0
            if on:
                frames_s.append(frames / wall)
            print(
                f"window {i} viewer {'on ' if on else 'off'}: {n} ticks, latency p99 "
                f"{p99(lat):.3f} ms, whole tick p99 {p99(full):.3f} ms, jitter p99 "
                f"{p99(jit):.3f} ms, misses {st.deadline_misses - m0}"
                + (f", {frames} frames ({frames / wall:.1f}/s)" if on else ""),
                flush=True,
            )
            i += 1
        if host.flying:
            await host.stop("bench done")
        fs = feed.as_dict()

    print()
    print(f"5v2, embedded mock, speedup 1, {args.pairs} pairs of {args.window_ticks}-tick "
          f"windows, feed at {args.rate_hz:g} Hz")
    for on in (False, True):
        a = arms[on]
        print(
            f"viewer {'on ' if on else 'off'}: {len(a['full'])} ticks; controller latency p99 "
            f"{p99(a['lat']):.3f} ms; whole tick p99 {p99(a['full']):.3f} ms (median of "
            f"windows {statistics.median(a['p99']):.3f}); jitter p99 {p99(a['jit']):.3f} ms; "
            f"deadline misses {misses[on]}"
        )
    off, on_ = arms[False], arms[True]
    print(
        f"ratio on/off: controller latency p99 {p99(on_['lat']) / p99(off['lat']):.3f}, "
        f"whole tick p99 {p99(on_['full']) / p99(off['full']):.3f}, "
        f"jitter p99 {p99(on_['jit']) / p99(off['jit']):.3f}"
    )
    print(f"viewer frames/s: {', '.join(f'{x:.1f}' for x in frames_s)}; feed {fs}")


if __name__ == "__main__":
    torch.set_num_threads(1)
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--pairs", type=int, default=4)
    ap.add_argument("--window-ticks", type=int, default=200)
    ap.add_argument("--rate-hz", type=float, default=5.0)
    asyncio.run(main(ap.parse_args()))
