"""Lockstep throughput: simulated seconds per wall second of ``--speedup max``, and where
the wall time goes.

One embedded engagement (mock SITL and bridge in this process, on the virtual clock) per
run, as ``swarmctl engage --scenario 5v2 --speedup max --seed 3`` flies it, timed from
the start of the engagement to its end (interpreter start and imports are not in it;
``--cli`` times the whole command as well). Printed: simulated duration, wall and CPU
time, their ratios, and the clock's counters. The baseline, in the same run, is the bare
world: the same number of batch-1 world steps with the rule-based pursuer's actions, the
part of a lockstep step no MAVLink exchange can remove.

``--digest`` flies it once more with a .tlog recorded on the virtual clock and prints
the SHA-256 of that file beside the outcome, capture times and tick count (and times
the codecs on the frames the mock sent: pymavlink's parser and ``pack`` against the fast
decoder and the mock's encoder, per frame): two builds
(this tree and a worktree of the commit before a change, ``PYTHONPATH`` choosing which
one runs) that print the same digest flew the same engagement, frame for frame.

``--compare N`` flies it ``2 N`` times more, alternating the issue 11 fast paths off
(the same-run baseline: every datagram through pymavlink's parser, every message
through pymavlink's ``pack``, one datagram a message; ``_fast_paths``) and on, and
prints each run's wall and CPU time and the ratios of the medians.

``--stages`` times the engagement's stages with the process clock around each call
(:data:`TIMED`: a microsecond or so a call, so the shares are what a run without it
spends). ``--profile`` attributes the CPU time with cProfile instead, which charges
every Python call and so inflates pure-Python code (pymavlink's parser most) several
times against C-heavy code (torch): its shares are not the run's (issue 11's first
profile put 23 % in MAVLink decoding; timed, decoding and registry were 10 %).

Usage: ``.venv/bin/python bench/bench_lockstep.py [--scenario 5v2] [--seed 3]
[--policy brnn] [--stages] [--profile] [--cli] [--digest] [--compare N]``
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import cProfile
import hashlib
import importlib
import math
import os
import pstats
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import torch

from policy.registry import resolve_policy
from swarmcore import BatchedWorld
from swarmcore import clock as clock_mod
from swarmcore.scenario import load_scenario
from swarmctl.embedded import fly_embedded
from swarmctl.record import TlogWriter

#: (label, function name, file suffix): cumulative CPU time of these frames (disjoint)
STAGES = [
    ("mock: world step, vehicles, snapshots", "_step", "sitl_mock/mavlink/sitl.py"),
    # send_due (which calls emit for heartbeats) where it exists, emit before it
    ("mock: telemetry encoding and sends", "send_due|emit", "sitl_mock/mavlink/vehicle.py"),
    ("mock: setpoints and commands received", "datagram_received", "mavlink/endpoints.py"),
    ("bridge: MAVLink decoding and registry", "datagram_received", "swarmctl/link.py"),
    ("bridge: control tick (policy, safety, sends)", "tick", "swarmctl/controller.py"),
    ("lockstep clock: quiescence and timers", "_quiescent", "swarmcore/clock.py"),
]


#: (label, module, class, method): the stages ``--stages`` times (the mock's step
#: holds the world step, its snapshot and actions; the control tick holds the policy)
TIMED = [
    ("mock: world step, actions, snapshot (all)", "sitl_mock.mavlink.sitl", "MockSitl", "_step"),
    ("  world step (swarmcore.world, torch)", "swarmcore.world", "BatchedWorld", "step"),
    ("  snapshot after the step", "sitl_mock.mavlink.sitl", "MockSitl", "_snapshot"),
    ("  autopilot actions", "sitl_mock.mavlink.sitl", "MockSitl", "_actions"),
    ("mock: telemetry built, encoded, sent", "sitl_mock.mavlink.vehicle", "SimVehicle", "send_due"),
    ("mock: datagrams received", "sitl_mock.mavlink.endpoints", "UdpLink", "datagram_received"),
    ("bridge: datagrams received (decode, registry)", "swarmctl.link", "_DatagramProtocol",
     "datagram_received"),
    ("  registry and telemetry store", "swarmctl.registry", "Registry", "handle"),
    ("bridge: control tick (all)", "swarmctl.controller", "Controller", "tick"),
    ("  policy act", "policy.learned", "LearnedPolicy", "act"),
]  # fmt: skip


@contextlib.contextmanager
def _timed() -> Iterator[dict[str, list[float]]]:
    """Process time and calls of each :data:`TIMED` stage while inside."""
    acc: dict[str, list[float]] = {}
    saved = []
    for label, module, cls_name, name in TIMED:
        owner = getattr(importlib.import_module(module), cls_name, None)
        if owner is None or not hasattr(owner, name):
            continue  # a tree without this stage (send_due is new)
        real = getattr(owner, name)
        cell = acc.setdefault(label, [0.0, 0])

        def timed(*a: Any, _real: Any = real, _cell: list[float] = cell, **kw: Any) -> Any:
            t = time.process_time()
            try:
                return _real(*a, **kw)
            finally:
                _cell[0] += time.process_time() - t
                _cell[1] += 1

        saved.append((owner, name, real))
        setattr(owner, name, timed)
    try:
        yield acc
    finally:
        for owner, name, real in saved:
            setattr(owner, name, real)


def _fast_paths() -> list[tuple[Any, str]]:
    """(owner, attribute): the switches of the fast paths (True: on), where they exist
    (a tree from before them has none: ``--compare`` then says so)."""
    from sitl_mock.mavlink import MockSitl
    from sitl_mock.mavlink.dialect import Encoder
    from swarmctl.link import MavLink

    switches = [(MavLink, "fast_decode"), (Encoder, "fast"), (MockSitl, "pack_datagrams")]
    return [(owner, name) for owner, name in switches if hasattr(owner, name)]


def _set_fast(on: bool) -> None:
    for owner, name in _fast_paths():
        setattr(owner, name, on)


def _compare(args: argparse.Namespace) -> None:
    paths = _fast_paths()
    if not paths:
        print("compare: this tree has no fast-path switches")
        return
    print("compare: off/on", ", ".join(f"{o.__name__}.{n}" for o, n in paths))
    runs: dict[bool, list[tuple[float, float]]] = {False: [], True: []}
    for k in range(args.compare):
        for on in (False, True) if k % 2 == 0 else (True, False):
            _set_fast(on)
            run = asyncio.run(_engagement(args))
            runs[on].append((run["wall_s"], run["cpu_s"]))
            r = run["result"]
            print(
                f"  round {k + 1} fast {'on ' if on else 'off'}: {r.outcome}, "
                f"{r.duration_s:.1f} s, {r.loop['ticks']} ticks, wall {run['wall_s']:.2f} s, "
                f"CPU {run['cpu_s']:.2f} s (sim/CPU {r.duration_s / run['cpu_s']:.1f}x), "
                f"load {os.getloadavg()[0]:.1f}"
            )
    _set_fast(True)
    med = {on: [statistics.median(x[i] for x in runs[on]) for i in (0, 1)] for on in runs}
    print(
        f"compare: medians off wall {med[False][0]:.2f} s / CPU {med[False][1]:.2f} s, "
        f"on {med[True][0]:.2f} s / {med[True][1]:.2f} s: "
        f"off/on wall {med[False][0] / med[True][0]:.2f}x, CPU {med[False][1] / med[True][1]:.2f}x"
    )


def _bare_world_s(sc: Any, steps: int) -> float:
    """Wall seconds of ``steps`` batch-1 world steps with the rule-based actions."""
    world = BatchedWorld(sc, 1, seed=3)
    pol = resolve_policy("heuristic", sc)
    t0 = time.perf_counter()
    with torch.inference_mode():
        for _ in range(steps):
            world.step(pol.act(world.team_state()))
            world.reset(~world.running)
    return time.perf_counter() - t0


async def _engagement(args: argparse.Namespace) -> dict[str, Any]:
    sc = load_scenario(args.scenario)
    policy = resolve_policy(args.policy, sc)
    made: list[Any] = []
    real_init = clock_mod.VirtualClock.__init__

    def init(self: Any, *a: Any, **kw: Any) -> None:
        real_init(self, *a, **kw)
        made.append(self)

    clock_mod.VirtualClock.__init__ = init  # type: ignore[method-assign]
    prof = cProfile.Profile(time.process_time) if args.profile else None
    timing = _timed() if getattr(args, "stages", False) else contextlib.nullcontext({})
    t0, c0 = time.perf_counter(), time.process_time()
    if prof is not None:
        prof.enable()
    try:
        with timing as stages:
            result = await fly_embedded(sc, policy, seed=args.seed, speedup="max")
    finally:
        if prof is not None:
            prof.disable()
        clock_mod.VirtualClock.__init__ = real_init  # type: ignore[method-assign]
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    out = {"result": result, "wall_s": wall, "cpu_s": cpu, "clock": made[-1], "sc": sc}
    out["stages"] = stages
    if prof is not None:
        out["stats"] = pstats.Stats(prof)
    return out


async def _digest(args: argparse.Namespace) -> str:
    """The engagement again, recorded: its outcome, captures, ticks and the tlog's hash."""
    sc = load_scenario(args.scenario)
    with tempfile.TemporaryDirectory() as tmp:
        tlog = TlogWriter(Path(tmp) / "run.tlog")
        try:
            r = await fly_embedded(
                sc, resolve_policy(args.policy, sc), seed=args.seed, speedup="max", recorder=tlog
            )
        finally:
            tlog.close()
        data = tlog.path.read_bytes()
        digest = hashlib.sha256(data).hexdigest()
    d = r.as_dict()
    return (
        f"digest: {d['outcome']}, evaders {d['evaders']}, {d['duration_s']} s, "
        f"{d['loop']['ticks']} ticks, {d['loop']['setpoints_sent']} setpoints, "
        f"{tlog.frames} tlog frames, sha256 {digest}\n" + _codec(data)
    )


def _codec(tlog: bytes) -> str:
    """Per frame, on the frames the mock sent in the recorded engagement: pymavlink's
    parser against ``decode_datagram``, pymavlink's ``pack`` against the mock's encoder
    (best of three passes each; a tree without them says so)."""
    try:
        from sitl_mock.mavlink.dialect import Encoder
        from swarmctl.fast_decode import decode_datagram
    except ImportError:
        return "codec: this tree has no fast decoder"
    from swarmctl.link import new_parser

    frames, i = [], 0
    while i < len(tlog):
        i += 8  # the tlog's timestamp
        n = 12 + tlog[i + 1] + (13 if tlog[i + 2] & 1 else 0)
        if tlog[i + 5] != 255:  # not the ground station's own
            frames.append(tlog[i : i + n])
        i += n
    parser = new_parser()
    msgs = [parser.parse_buffer(f)[0] for f in frames]
    fast, slow = Encoder(1), Encoder(1)
    slow.fast = False

    def per_frame_us(fn: Any, items: list[Any]) -> float:
        best = math.inf
        for _ in range(3):
            t = time.process_time()
            for x in items:
                fn(x)
            best = min(best, time.process_time() - t)
        return 1e6 * best / len(items)

    a, b = per_frame_us(parser.parse_buffer, frames), per_frame_us(decode_datagram, frames)
    c, e = per_frame_us(slow.pack, msgs), per_frame_us(fast.pack, msgs)
    return (
        f"codec on the mock's {len(frames)} frames: decode pymavlink {a:.1f} us, fast {b:.1f} us "
        f"({a / b:.1f}x); pack pymavlink {c:.1f} us, fast {e:.1f} us ({c / e:.1f}x) a frame"
    )


def _stages(stats: pstats.Stats) -> list[tuple[str, float]]:
    total = max(v[3] for v in stats.stats.values())  # type: ignore[attr-defined]
    rows = []
    for label, names, suffix in STAGES:
        for name in names.split("|"):  # the first that ran
            cum = sum(
                v[3]
                for (f, _, n), v in stats.stats.items()  # type: ignore[attr-defined]
                if n == name and f.endswith(suffix)
            )
            if cum > 0:
                break
        rows.append((label, cum))
    rest = total - sum(c for _, c in rows)
    rows.append(("everything else (event loop, sockets, engagement)", rest))
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="5v2")
    ap.add_argument("--seed", type=int, default=3)
    ap.add_argument("--policy", default="brnn")
    ap.add_argument("--profile", action="store_true")
    ap.add_argument("--stages", action="store_true", help="time the stages (process clock)")
    ap.add_argument("--cli", action="store_true", help="also time the whole engage command")
    ap.add_argument("--digest", action="store_true", help="also print the tlog's SHA-256")
    ap.add_argument("--compare", type=int, default=0, metavar="N",
                    help="N rounds of fast paths off and on, alternating")  # fmt: skip
    args = ap.parse_args()
    torch.set_num_threads(1)
    print(f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
    run = asyncio.run(_engagement(args))
    r, clock = run["result"], run["clock"]
    sim = r.duration_s
    ticks = r.loop["ticks"]
    print(
        f"{args.scenario} seed {args.seed} {args.policy}: {r.outcome}, {sim:.1f} s simulated, "
        f"{ticks} ticks, {clock.advances} clock advances, {clock.fired} timers, "
        f"{clock.tally.sent_total} lockstep datagrams, {clock.lost_datagrams} lost"
    )
    print(
        f"engagement wall {run['wall_s']:.2f} s (sim/wall {sim / run['wall_s']:.1f}x), "
        f"CPU {run['cpu_s']:.2f} s (sim/CPU {sim / run['cpu_s']:.1f}x), "
        f"{1e3 * run['wall_s'] / ticks:.1f} ms wall per tick"
        + (" (profiled)" if args.profile else "")
    )
    steps = round(sim / run["sc"].timing.dt_s)
    bare = _bare_world_s(run["sc"], steps)
    print(
        f"baseline: {steps} bare world steps {bare:.2f} s (sim/wall {sim / bare:.1f}x); "
        f"the engagement costs {run['wall_s'] / bare:.1f}x the bare world"
    )
    if "stats" in run:
        rows = _stages(run["stats"])
        total = sum(c for _, c in rows)
        print(f"CPU time by stage (profiled, {total:.2f} s):")
        for label, cum in rows:
            print(f"  {label:52s} {cum:6.2f} s {100 * cum / total:5.1f} %")
    if run["stages"]:
        print(f"CPU time by stage (timed around each call, of {run['cpu_s']:.2f} s):")
        for label, (cpu_s, calls) in run["stages"].items():
            share = 100 * cpu_s / run["cpu_s"]
            print(f"  {label:48s} {cpu_s:6.2f} s {share:5.1f} %  {int(calls):6d} calls")
    if args.compare:
        args.stages = False
        _compare(args)
    if args.digest:
        print(asyncio.run(_digest(args)))
    if args.cli:
        argv = [sys.executable, "-m", "swarmctl.cli", "engage", "--scenario", args.scenario,
                "--speedup", "max", "--seed", str(args.seed), "--policy", args.policy,
                "--json"]  # fmt: skip
        t0, ru0 = time.perf_counter(), resource.getrusage(resource.RUSAGE_CHILDREN)
        subprocess.run(argv, check=True, capture_output=True)
        wall = time.perf_counter() - t0
        ru1 = resource.getrusage(resource.RUSAGE_CHILDREN)
        cpu = ru1.ru_utime - ru0.ru_utime + ru1.ru_stime - ru0.ru_stime
        print(
            f"whole command (interpreter, imports, engagement): wall {wall:.2f} s "
            f"(sim/wall {sim / wall:.1f}x), CPU {cpu:.2f} s (sim/CPU {sim / cpu:.1f}x)"
        )


if __name__ == "__main__":
    main()
