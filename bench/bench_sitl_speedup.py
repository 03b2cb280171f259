"""The mock SITL's highest speedup at which every telemetry stream keeps its rate (5v2).

The mock runs in a worker process (as ``swarmctl sitl`` would); this process receives
its shared GCS link on a raw UDP socket in a thread, parses every datagram with
pymavlink and counts messages per (system id, message type). For each speedup of a
ladder, after a warm-up, it measures for a fixed wall window and reports per stream:

    simulated rate = messages / (wall window x speedup)

A speedup *keeps the rates* when every stream of every vehicle reaches at least 95 % of
its configured simulated rate and the world dropped no steps. The baseline in the same
run is speedup 1 (real time), and the bare ``BatchedWorld.step`` bound ``dt / step
time`` shows how much of the budget the MAVLink emulation itself takes.

Usage: ``.venv/bin/python bench/bench_sitl_speedup.py [--scenario 5v2] [--window-s 3]
[--ladder 1,5,10,15,20,25,30,40,50]``
"""

from __future__ import annotations

import argparse
import asyncio
import multiprocessing as mp
import os
import socket
import threading
import time
from collections import Counter
from typing import Any

os.environ.setdefault("MAVLINK20", "1")

KEEP_FRACTION = 0.95


def _worker(conn: Any, scenario_name: str, port: int) -> None:
    """Runs trials on request: ``(speedup, warmup_s, window_s)`` -> the mock's counters."""
    import torch

    torch.set_num_threads(1)
    from sitl_mock.mavlink import MockSitl
    from swarmcore import load_scenario

    sc = load_scenario(scenario_name)

    async def trial(speedup: float, warmup_s: float, window_s: float) -> dict[str, Any]:
        async with MockSitl(sc, seed=0, speedup=speedup, gcs=("127.0.0.1", port)) as sitl:
            await asyncio.sleep(warmup_s)
            conn.send(("measuring", None))
            c0 = sitl.counters()
            w0, s0 = float(sitl.world.t_s[0]), sitl.sim_time_s
            await asyncio.sleep(window_s)
            c1 = sitl.counters()
            w1, s1 = float(sitl.world.t_s[0]), sitl.sim_time_s
            return {
                "skipped_steps": c1["skipped_steps"] - c0["skipped_steps"],
                "late_steps": c1["late_steps"] - c0["late_steps"],
                "missed_stream_slots": c1["missed_stream_slots"] - c0["missed_stream_slots"],
                "world_over_clock": (w1 - w0) / max(s1 - s0, 1e-9),
            }

    conn.send(("ready", None))
    while True:
        req = conn.recv()
        if req is None:
            return
        conn.send(("done", asyncio.run(trial(*req))))


class Receiver(threading.Thread):
    """Counts MAVLink messages per (sysid, type) on a UDP socket while ``counting``."""

    def __init__(self) -> None:
        super().__init__(daemon=True)
        from pymavlink.dialects.v20 import ardupilotmega as mavlink

        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 8 << 20)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.2)
        self.port = self.sock.getsockname()[1]
        self.parser = mavlink.MAVLink(None)
        self.parser.robust_parsing = True
        self.counts: Counter[tuple[int, str]] = Counter()
        self.first: dict[tuple[int, str], float] = {}
        self.last: dict[tuple[int, str], float] = {}
        self.seq_gaps: Counter[int] = Counter()
        self._last_seq: dict[int, int] = {}
        self.counting = False
        self.stop = False

    def run(self) -> None:
        while not self.stop:
            try:
                data = self.sock.recv(4096)
            except TimeoutError:
                continue
            for m in self.parser.parse_buffer(data) or []:
                if m.get_type() == "BAD_DATA":
                    continue
                sid = m.get_srcSystem()
                seq = m.get_seq()
                last = self._last_seq.get(sid)
                self._last_seq[sid] = seq
                if self.counting:
                    key = (sid, m.get_type())
                    now = time.monotonic()
                    self.counts[key] += 1
                    self.first.setdefault(key, now)
                    self.last[key] = now
                    if last is not None:
                        self.seq_gaps[sid] += (seq - last - 1) % 256


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scenario", default="5v2")
    ap.add_argument("--window-s", type=float, default=3.0, help="wall seconds measured per speedup")
    ap.add_argument("--warmup-s", type=float, default=1.0)
    ap.add_argument("--ladder", default="1,5,10,15,20,25,30,40,50,70,100")
    args = ap.parse_args()
    ladder = [float(x) for x in args.ladder.split(",")]

    import torch

    torch.set_num_threads(1)
    from sitl_mock.mavlink import DEFAULT_EVADER_RATES_HZ, DEFAULT_PURSUER_RATES_HZ, MockSitl
    from swarmcore import load_scenario
    from swarmcore.world import BatchedWorld

    sc = load_scenario(args.scenario)
    # The bound set by the world alone: dt / (one batch-1 world step), same machine, same run.
    world = BatchedWorld(sc, 1, seed=0)
    act = torch.zeros(1, sc.n_pursuers, 3)
    act[..., 0] = 1.5707963
    act[..., 2] = 1.0
    for _ in range(50):
        world.step(act)
    t = time.perf_counter()
    n = 500
    for _ in range(n):
        world.step(act)
        if not bool(world.running[0]):
            world.reset()
    world_step_s = (time.perf_counter() - t) / n
    mock = MockSitl(sc, seed=0)
    mock._start_episode()
    t = time.perf_counter()
    for _ in range(n):
        mock._step()
    mock_step_s = (time.perf_counter() - t) / n

    rx = Receiver()
    rx.start()
    ctx = mp.get_context("spawn")
    parent, child = ctx.Pipe()
    proc = ctx.Process(target=_worker, args=(child, args.scenario, rx.port), daemon=True)
    proc.start()
    if parent.recv()[0] != "ready":
        raise RuntimeError("the mock worker did not start")

    expected = {}
    for sid in range(1, sc.n_pursuers + 1):
        for name, hz in DEFAULT_PURSUER_RATES_HZ.items():
            expected[(sid, name)] = hz
    for j in range(sc.n_evaders):
        for name, hz in DEFAULT_EVADER_RATES_HZ.items():
            expected[(101 + j, name)] = hz
    total_hz = sum(expected.values())

    load = os.getloadavg()
    print(f"scenario {sc.label}: {len(expected)} streams, {total_hz:.0f} messages per simulated s")
    print(f"cpu: {os.cpu_count()} cores, load average {load[0]:.2f} at start")
    print(
        f"bare world step {world_step_s * 1e3:.2f} ms"
        f" -> bound {sc.timing.dt_s / world_step_s:.0f}x;"
        f" mock step (world + autopilots + telemetry snapshot) {mock_step_s * 1e3:.2f} ms"
        f" -> bound {sc.timing.dt_s / mock_step_s:.0f}x"
    )
    print(
        f"{'speedup':>8} {'min rate':>9} {'worst stream':>26} {'seq gaps':>8} "
        f"{'skipped':>7} {'late':>6} {'missed':>6} {'world/clk':>9}  keeps"
    )
    best = None
    for speedup in ladder:
        # At least four messages of the slowest (1 Hz) streams in every window.
        window_s = max(args.window_s, 4.0 / speedup)
        parent.send((speedup, args.warmup_s, window_s))
        if parent.recv()[0] != "measuring":
            raise RuntimeError("the mock worker is out of step")
        rx.counts.clear()
        rx.first.clear()
        rx.last.clear()
        rx.seq_gaps.clear()
        rx.counting = True
        t0 = time.monotonic()
        _, mock_counters = parent.recv()
        rx.counting = False
        wall = time.monotonic() - t0
        # Rate from arrival times of the first and last message of each stream, in
        # simulated time: no quantisation by the window edges.
        ratios = {}
        for k, hz in expected.items():
            n_rx = rx.counts.get(k, 0)
            span_s = (rx.last.get(k, 0.0) - rx.first.get(k, 0.0)) * speedup
            ratios[k] = (n_rx - 1) / span_s / hz if n_rx >= 3 and span_s > 0 else 0.0
        del wall
        worst_key = min(ratios, key=ratios.__getitem__)
        worst = ratios[worst_key]
        keeps = worst >= KEEP_FRACTION and mock_counters["skipped_steps"] == 0
        if keeps:
            best = speedup
        print(
            f"{speedup:8g} {worst:9.3f} {f'{worst_key[0]}/{worst_key[1]}':>26} "
            f"{sum(rx.seq_gaps.values()):8d} {mock_counters['skipped_steps']:7d} "
            f"{mock_counters['late_steps']:6d} {mock_counters['missed_stream_slots']:6d} "
            f"{mock_counters['world_over_clock']:9.3f}  {'yes' if keeps else 'NO'}"
        )
        if not keeps and worst < 0.5:
            break
    parent.send(None)
    proc.join(timeout=10)
    rx.stop = True
    print(
        f"highest speedup keeping every stream's simulated rate (>= {KEEP_FRACTION:.0%}): "
        f"{best if best is not None else 'none'}x (baseline: speedup 1 = real time)"
    )


if __name__ == "__main__":
    main()
