"""The web view's cost to the control loop: a 5v2 engagement's tick with and without a
connected viewer, alternating windows of the same run.

A control plane (real uvicorn) flies 5v2 against the embedded mock SITL in real time
(speedup 1, 10 Hz). The run is a sequence of windows of ``--window-ticks`` engaged
ticks, in pairs whose order alternates (off-on, on-off, ...). One viewer process runs
for the whole run; in an "on" window it reads ``/web/stream`` (server-sent events: the
feed builds and serialises a frame at its rate and hands it to the viewer), in an "off"
window it is not connected (the tick still hands the feed its snapshot: that hook is
always there). So the arms differ by the connection alone. An engagement that ends
mid-window is replaced by a new one and the window is flown again.

Printed per window: the controller's own tick latency p99 (``stats.latency_ms``), the
whole tick's p99 including its listeners (the web feed's hook among them: the bench
times ``Controller.tick`` from outside) and its thread CPU time p99 (what the tick
costs, whoever else shares the cores), the wake-up jitter p99 (what a frame built on
the same event loop would delay), deadline misses, and in "on" windows the frames the
viewer got. Then each arm's figures over all its ticks, the garbage collections that
ran inside ticks, and the ratios on/off: of the pooled p99s, and the median over the
pairs of the ratio within a pair (two neighbouring windows: robust to a stall of the
shared machine that hits one window).

Usage: ``.venv/bin/python bench/bench_web_view.py [--pairs 6] [--window-ticks 300]
[--rate-hz 5]``
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import gc
import os
import statistics
import sys
import time

import numpy as np
import torch

from swarmcore.scenario import load_scenario
from swarmctl.api.host import EngagementHost
from swarmctl.api.launchers import embedded_launcher
from swarmctl.api.models import StartEngagement
from swarmctl.api.plane import ControlPlane, ControlPlaneConfig
from swarmctl.controller import Controller
from swarmctl.hotswap import builtin_record

# The viewer: one process for the whole run, in both arms, so that "on" and "off" differ
# only by its connection. "on" on its stdin opens /web/stream and reads it as a
# browser's EventSource would; "off" closes it (at the next line, within a frame).
VIEWER = r"""
import sys, threading, httpx
want = threading.Event()

def stream():
    n = 0
    while True:
        want.wait()
        with httpx.stream("GET", sys.argv[1] + "/web/stream", timeout=None) as r:
            first = True
            for line in r.iter_lines():
                if line.startswith("data: "):
                    n += 1
                    if first:
                        print("ready", flush=True)
                        first = False
                    print(n, flush=True)
                if not want.is_set():
                    break
        print("closed", flush=True)

threading.Thread(target=stream, daemon=True).start()
for cmd in sys.stdin:
    (want.set if cmd.strip() == "on" else want.clear)()
"""


def p99(xs: list[float]) -> float:
    return float(np.percentile(xs, 99)) if xs else float("nan")


class TickTimer:
    """Times the whole ``Controller.tick`` (listeners included) from outside: wall time,
    the thread's CPU time (what the tick itself costs, whoever else runs), and the
    garbage collections that ran inside it."""

    def __init__(self, ctl: Controller, gcs: GcWatch) -> None:
        self.ms: list[float] = []
        self.cpu_ms: list[float] = []  # the loop thread's CPU time in the tick
        inner = ctl.tick

        def timed() -> None:
            t, c = time.perf_counter(), time.thread_time()
            gcs.in_tick = True
            try:
                inner()
            finally:
                gcs.in_tick = False
            self.cpu_ms.append((time.thread_time() - c) * 1e3)
            self.ms.append((time.perf_counter() - t) * 1e3)

        ctl.tick = timed  # type: ignore[method-assign]


class GcWatch:
    """Garbage collections per arm: how many, and how many and how long inside a tick
    (a frame's allocations could make the tick pay for collections it did not cause)."""

    def __init__(self) -> None:
        self.in_tick = False
        self.arm: bool | None = None
        # all, in ticks, ms in ticks, generation-2 collections, the longest ms
        self.counts = {on: [0, 0, 0.0, 0, 0.0] for on in (False, True)}
        self._t = 0.0
        gc.callbacks.append(self._cb)

    def _cb(self, phase: str, info: dict[str, int]) -> None:
        if phase == "start":
            self._t = time.perf_counter()
        elif self.arm is not None:
            ms = (time.perf_counter() - self._t) * 1e3
            c = self.counts[self.arm]
            c[0] += 1
            c[3] += info["generation"] == 2
            c[4] = max(c[4], ms)
            if self.in_tick:
                c[1] += 1
                c[2] += ms


class Viewer:
    """The viewer process (see ``VIEWER``) and the frames it has read."""

    def __init__(self, proc: asyncio.subprocess.Process) -> None:
        self.proc = proc
        self.frames = 0
        self._said: asyncio.Queue[str] = asyncio.Queue()
        self._task = asyncio.create_task(self._read())

    @classmethod
    async def start(cls, url: str) -> Viewer:
        proc = await asyncio.create_subprocess_exec(
            sys.executable, "-c", VIEWER, url,
            stdin=asyncio.subprocess.PIPE, stdout=asyncio.subprocess.PIPE,
            # Its own session, so its own scheduling group (Linux autogroup): a browser
            # runs on another machine or in another desktop session, not in the CPU
            # share of the ground station's process group.
            start_new_session=True,
        )
        return cls(proc)

    async def _read(self) -> None:
        assert self.proc.stdout is not None
        async for ln in self.proc.stdout:
            word = ln.decode().strip()
            if word.isdigit():
                self.frames = int(word)
            else:
                await self._said.put(word)

    async def _tell(self, cmd: str, answer: str) -> None:
        assert self.proc.stdin is not None
        self.proc.stdin.write(cmd.encode() + b"\n")
        await self.proc.stdin.drain()
        said = await asyncio.wait_for(self._said.get(), 60)
        if said != answer:
            raise RuntimeError(f"the viewer said {said!r} to {cmd!r}")

    async def connect(self) -> None:
        await self._tell("on", "ready")

    async def disconnect(self) -> None:
        await self._tell("off", "closed")

    async def close(self) -> None:
        self.proc.terminate()
        await self.proc.wait()
        self._task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await self._task


async def main(args: argparse.Namespace) -> None:
    load0 = os.getloadavg()
    sc = load_scenario("5v2")
    host = EngagementHost(sc, launcher=embedded_launcher(speedup=1.0))
    cfg = ControlPlaneConfig(api_port=0, token="bench")
    order = []
    for k in range(args.pairs):
        order += [False, True] if k % 2 == 0 else [True, False]
    keys = ("lat", "full", "cpu", "jit")
    arms: dict[bool, dict[str, list[float]]] = {on: {k: [] for k in keys} for on in (False, True)}
    windows: list[dict[str, float]] = []  # per window: its p99s
    misses = {False: 0, True: 0}
    frames_s: list[float] = []
    seed = 0
    gcs = GcWatch()
    timers: dict[int, TickTimer] = {}
    async with ControlPlane(host, builtin_record("heuristic", sc), cfg) as plane:
        assert plane.url is not None
        assert plane.server is not None
        feed = plane.server.config.app.state.web
        feed.rate_hz = args.rate_hz
        view = await Viewer.start(plane.url)

        async def running_controller() -> Controller:
            nonlocal seed
            while True:
                ctl = host.controller()
                if host.state == "running" and ctl is not None and ctl.engaged:
                    if id(ctl) not in timers:
                        timers[id(ctl)] = TickTimer(ctl, gcs)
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
            if on:
                await view.connect()
            st = ctl.stats
            t0, m0, f0 = st.ticks, st.deadline_misses, len(timer.ms)
            w0, frames0 = time.perf_counter(), view.frames
            gc0 = list(gcs.counts[on])
            gcs.arm = on
            while st.ticks < t0 + args.window_ticks and host.controller() is ctl:
                await asyncio.sleep(0.1)
            gcs.arm = None
            wall = time.perf_counter() - w0
            frames = view.frames - frames0
            if on:
                await view.disconnect()
            if host.controller() is not ctl:
                gcs.counts[on] = gc0  # the window is flown again: its collections too
                res = host.result
                why = f"{res.outcome}: {res.reason}" if res else "?"
                print(f"  window {i}: the engagement ended ({why}); again", flush=True)
                continue
            n = st.ticks - t0
            got = {
                "lat": list(st.latency_ms)[-n:],
                "jit": list(st.jitter_ms)[-n:],
                "full": timer.ms[f0 : f0 + n],
                "cpu": timer.cpu_ms[f0 : f0 + n],
            }
            for k in keys:
                arms[on][k] += got[k]
            w = {k: p99(v) for k, v in got.items()}
            windows.append(w)
            misses[on] += st.deadline_misses - m0
            if on:
                frames_s.append(frames / wall)
            print(
                f"window {i} viewer {'on ' if on else 'off'}: {n} ticks, p99: controller "
                f"latency {w['lat']:.3f} ms, whole tick {w['full']:.3f} ms, its CPU time "
                f"{w['cpu']:.3f} ms, jitter {w['jit']:.3f} ms; misses {st.deadline_misses - m0}"
                + (f"; {frames} frames ({frames / wall:.1f}/s)" if on else ""),
                flush=True,
            )
            i += 1
        if host.flying:
            await host.stop("bench done")
        await view.close()
        fs = feed.as_dict()
    gc.callbacks.remove(gcs._cb)

    # Pair k is windows 2k and 2k+1, one of each arm, flown one after the other.
    pair_ratio = {
        k: statistics.median(
            windows[j + int(not order[j])][k] / windows[j + int(order[j])][k]
            for j in range(0, len(order), 2)
        )
        for k in keys
    }
    print()
    print(f"5v2, embedded mock, speedup 1, {args.pairs} pairs of {args.window_ticks}-tick "
          f"windows, feed at {args.rate_hz:g} Hz")
    print("| viewer | ticks | controller latency p99 | whole tick p99 | tick CPU time p99 | "
          "jitter p99 | deadline misses | GC in / out of ticks (ms in ticks; gen 2; longest) |")
    print("|---|---:|---:|---:|---:|---:|---:|---|")
    for on in (False, True):
        a = arms[on]
        c = gcs.counts[on]
        print(
            f"| {'on' if on else 'off'} | {len(a['full'])} | {p99(a['lat']):.2f} ms | "
            f"{p99(a['full']):.2f} ms | {p99(a['cpu']):.2f} ms | {p99(a['jit']):.2f} ms | "
            f"{misses[on]} | {c[1]} / {c[0] - c[1]} ({c[2]:.1f} ms; {c[3]}; {c[4]:.1f} ms) |"
        )
    off, on_ = arms[False], arms[True]
    names = {"lat": "controller latency", "full": "whole tick", "cpu": "tick CPU time",
             "jit": "jitter"}
    print("ratio on/off of the p99, pooled ticks: " + ", ".join(
        f"{names[k]} {p99(on_[k]) / p99(off[k]):.3f}" for k in keys))
    print("ratio on/off of the p99, median over the pairs of windows: " + ", ".join(
        f"{names[k]} {pair_ratio[k]:.3f}" for k in keys))
    print(f"viewer frames/s: {', '.join(f'{x:.1f}' for x in frames_s)}; feed {fs}")
    print(f"load average (1, 5, 15 min) before {load0}, after {os.getloadavg()}; "
          f"{os.cpu_count()} CPUs")


if __name__ == "__main__":
    torch.set_num_threads(1)
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--pairs", type=int, default=6)
    ap.add_argument("--window-ticks", type=int, default=300)
    ap.add_argument("--rate-hz", type=float, default=5.0)
    asyncio.run(main(ap.parse_args()))
