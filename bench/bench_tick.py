"""Where a control tick's time goes: the tick against the policy alone, and a profile.

The bridge runs with synthetic, fresh telemetry and real sends to a loopback sink (as
``bench_bridge_scale.py --bridge``), and the loop is not running: the script calls
``Controller.tick()`` itself, ``--ticks`` times per fleet size, and times each call
(wall clock, ``perf_counter``, and the thread's CPU time, which a loaded machine
inflates less). The baseline, measured in the same run on the same
states, is the policy's own ``act`` under ``torch.inference_mode``: the tick's overhead
is what it costs beyond that. ``--profile`` prints the top functions of a cProfile of
the ticks (cumulative time), to see which stage the overhead is in; ``--stages`` the
thread CPU p50 of each stage of the tick (each stage's function wrapped by a timer, a
microsecond or two a call). ``--compare`` also
ticks every state a second time with pymavlink's message objects instead of the fast
encoder (``Controller.fast_encode = False``, the old send path), alternating which goes
first: the same-run baseline of the encoder. ``--gap-ms G`` pauses G ms before each timed
tick, as the engagement's loop does between its ticks (100 ms at 10 Hz): ``--gaps
0,10,100`` alternates the pauses round by round (``--rounds``) in one process, the
same-run baseline of what a pause costs the tick that follows it; ``--spin-ms S`` spends
the last S ms of each pause spinning instead of sleeping (is it the CPU's idle state?).

Usage: ``.venv/bin/python bench/bench_tick.py [--sizes 5,200] [--ticks 500]
[--policy brnn] [--profile] [--stages] [--compare] [--gaps 0,10,100 [--rounds 3]
[--spin-ms S]]``
"""

from __future__ import annotations

import argparse
import asyncio
import cProfile
import io
import os
import pstats
import socket
import statistics
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from policy.registry import resolve_policy
from swarmcore.clock import ScaledClock
from swarmcore.scenario import Scenario, load_scenario
from swarmctl.autopilots import Px4
from swarmctl.bridge import Bridge
from swarmctl.registry import Vehicle


def _scenario(n: int, tmp: Path) -> Scenario:
    base = load_scenario("5v2")
    if n == base.n_pursuers:
        return base
    text = base.to_toml().replace("pursuers = 5", f"pursuers = {n}", 1)
    text = text.replace('name = "5v2"', f'name = "5v2-x{n}"', 1)
    path = tmp / f"5v2-x{n}.toml"
    path.write_text(text, encoding="utf-8")
    return load_scenario(path)


def _pct(xs: list[float], q: float) -> float:
    return float(np.percentile(xs, q))


def _drain(sink: socket.socket) -> None:
    sink.setblocking(False)
    try:
        while True:
            sink.recv(4096)
    except BlockingIOError:
        pass


#: The tick's stages ``--stages`` times: (label, owner, attribute); nested rows are
#: part of the rows above them.
_STAGES = (
    ("tick", "swarmctl.controller:Controller", "tick"),
    ("team state (telemetry to torch)", "swarmctl.telemetry:TelemetryStore", "team_state"),
    ("policy and its checks", "swarmctl.controller:Controller", "_actions"),
    ("- policy act", "policy.learned:LearnedPolicy", "act"),
    ("  - observation", "policy.learned", "observations_np"),
    ("  - actor (encoder, GRU, head)", "policy.batch1:Batch1Actor", "__call__"),
    ("    - GRU", "policy.batch1:Batch1Actor", "_gru"),
    ("  - action head", "policy.learned", "unit_to_action_np"),
    ("- output checks", "swarmctl.controller:Controller", "_checked"),
    ("safety layer", "swarmctl.safety:SafetyLayer", "apply_np"),
    ("- separation", "swarmctl.safety:SafetyLayer", "_separate"),
    ("- geofence", "swarmctl.safety:SafetyLayer", "_fence"),
    ("tilt clip", "swarmctl.controller:Controller", "_clip_tilt"),
    ("send", "swarmctl.controller:Controller", "_send"),
    ("- quaternions and thrust", "swarmctl.controller", "attitude_targets"),
)


def _timed_stages() -> tuple[dict[str, list[float]], Any]:
    """Wrap each of :data:`_STAGES` with a thread-CPU timer; returns the samples (ms) and
    an undo."""
    import importlib

    samples: dict[str, list[float]] = {label: [] for label, _, _ in _STAGES}
    undo: list[tuple[Any, str, Any]] = []
    for label, where, attr in _STAGES:
        mod, _, cls = where.partition(":")
        owner: Any = importlib.import_module(mod)
        if cls:
            owner = getattr(owner, cls)
        fn = getattr(owner, attr)

        def timed(*a: Any, _fn: Any = fn, _out: list[float] = samples[label], **k: Any) -> Any:
            c0 = time.thread_time()
            try:
                return _fn(*a, **k)
            finally:
                _out.append((time.thread_time() - c0) * 1e3)

        setattr(owner, attr, timed)
        undo.append((owner, attr, fn))

    def restore() -> None:
        for owner, attr, fn in undo:
            setattr(owner, attr, fn)

    return samples, restore


def _old_tick(ctl: Any, sink: socket.socket) -> float:
    """One tick of the same state through pymavlink's message objects (wall ms)."""
    ctl.fast_encode = False
    t0 = time.perf_counter()
    ctl.tick()
    ms = (time.perf_counter() - t0) * 1e3
    ctl.fast_encode = True
    _drain(sink)
    return ms


def _pause(gap_ms: float, spin_ms: float) -> None:
    """Sleep ``gap_ms``, its last ``spin_ms`` spinning on the clock instead."""
    end = time.perf_counter() + gap_ms / 1e3
    time.sleep(max(gap_ms - spin_ms, 0.0) / 1e3)
    while time.perf_counter() < end:
        pass


async def _measure(
    sc: Scenario,
    policy_name: str,
    ticks: int,
    profile: bool,
    compare: bool = False,
    stages: bool = False,
    gap_ms: float = 0.0,
    spin_ms: float = 0.0,
) -> dict[str, Any]:
    sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sink.bind(("127.0.0.1", 0))
    port = sink.getsockname()[1]
    n_p, n_e = sc.n_pursuers, sc.n_evaders
    policy = resolve_policy(policy_name, sc)
    bridge = Bridge(
        sc,
        [f"udpout:127.0.0.1:{port}"],
        policy,
        clock=ScaledClock(1.0),
        pursuer_ids=list(range(1, n_p + 1)),
        target_ids=list(range(n_p + 1, n_p + 1 + n_e)) if n_p > 100 else None,
    )
    rng = np.random.default_rng(0)
    out: dict[str, Any] = {"n": n_p, "policy": policy.name}
    async with bridge:
        bridge.controller.stop()  # the loop stays idle: this script ticks by hand
        link = bridge.links[0]
        tel, reg, ctl = bridge.telemetry, bridge.registry, bridge.controller
        for s in bridge.pursuer_ids:
            reg.vehicles[s] = Vehicle(s, 1, "pursuer", link, ("127.0.0.1", port), Px4(), 12)
        ctl.start_streaming(*bridge.pursuer_ids)
        for s in bridge.pursuer_ids:
            ctl.include(s)
        ctl.engage()

        def fresh_state() -> None:
            # A plausible spread of pursuers and targets, different every tick.
            tel.pos_enu_m[0][:] = rng.uniform((-600, -600, 60), (600, 600, 240), (n_p, 3))
            tel.vel_enu_m_s[0][:] = rng.uniform(-15, 15, (n_p, 3))
            tel.pos_enu_m[1][:] = rng.uniform((-300, -300, 80), (300, 300, 200), (n_e, 3))
            tel.vel_enu_m_s[1][:] = rng.uniform(-10, 10, (n_e, 3))
            now = bridge.clock.now()
            tel.t_pos_s[0][:] = now
            tel.t_pos_s[1][:] = now

        for _ in range(20):  # warm-up: torch's first calls of each op are slow
            fresh_state()
            ctl.tick()
        tick_ms: list[float] = []
        act_ms: list[float] = []
        tick_cpu_ms: list[float] = []
        act_cpu_ms: list[float] = []
        old_ms: list[float] = []
        prof = cProfile.Profile() if profile else None
        stage_ms, restore = _timed_stages() if stages else (None, None)
        for _ in range(ticks):
            fresh_state()
            state = tel.team_state(ctl.team_mask, ctl.e_active, 1.0)
            t0, c0 = time.perf_counter(), time.thread_time()
            with torch.inference_mode():
                policy.act(state)
            act_ms.append((time.perf_counter() - t0) * 1e3)
            act_cpu_ms.append((time.thread_time() - c0) * 1e3)
            old_first = compare and len(tick_ms) % 2 == 1
            if old_first:
                old_ms.append(_old_tick(ctl, sink))
            if gap_ms > 0:
                _pause(gap_ms, spin_ms)
            if prof is not None:
                prof.enable()
            t0, c0 = time.perf_counter(), time.thread_time()
            ctl.tick()
            tick_ms.append((time.perf_counter() - t0) * 1e3)
            tick_cpu_ms.append((time.thread_time() - c0) * 1e3)
            if prof is not None:
                prof.disable()
            _drain(sink)
            if compare and not old_first:
                old_ms.append(_old_tick(ctl, sink))
        if restore is not None:
            restore()
        out.update(
            tick_p50=_pct(tick_ms, 50),
            tick_p99=_pct(tick_ms, 99),
            act_p50=_pct(act_ms, 50),
            overhead_p50=statistics.median(t - a for t, a in zip(tick_ms, act_ms, strict=True)),
            tick_cpu_p50=_pct(tick_cpu_ms, 50),
            act_cpu_p50=_pct(act_cpu_ms, 50),
            sent=ctl.stats.setpoints_sent,
            old_p50=_pct(old_ms, 50) if old_ms else None,
        )
        if stage_ms is not None:
            # The last `ticks` samples: the bench's own baseline calls (act, team_state)
            # interleave with the tick's and are the same work.
            out["stages"] = {k: (_pct(v[-ticks:], 50) if v else None) for k, v in stage_ms.items()}
        if prof is not None:
            buf = io.StringIO()
            # BENCH_SORT=tottime for the leaves; BENCH_TOP rows (25)
            stats = pstats.Stats(prof, stream=buf)
            stats.sort_stats(os.environ.get("BENCH_SORT", "cumulative"))
            stats.print_stats(int(os.environ.get("BENCH_TOP", "25")))
            out["profile"] = buf.getvalue()
    sink.close()
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="5,200")
    ap.add_argument("--ticks", type=int, default=500)
    ap.add_argument("--policy", default="brnn", help="5 pursuers: brnn; larger: heuristic")
    ap.add_argument("--profile", action="store_true")
    ap.add_argument("--stages", action="store_true", help="thread CPU p50 of each stage")
    ap.add_argument(
        "--compare", action="store_true", help="also tick each state with the old encoder"
    )
    ap.add_argument(
        "--gaps", default="0", help="ms paused before each tick, comma-separated: alternated"
    )
    ap.add_argument("--rounds", type=int, default=1, help="with --gaps: rounds of all gaps")
    ap.add_argument("--spin-ms", type=float, default=0.0, help="spin the last S ms of a pause")
    args = ap.parse_args()
    gaps = [float(x) for x in args.gaps.split(",")]
    if any(g < 0 for g in gaps) or args.spin_ms < 0 or args.rounds < 1:
        ap.error("--gaps and --spin-ms must be >= 0 ms, --rounds >= 1")
    show_gap = len(gaps) > 1 or gaps[0] > 0
    torch.set_num_threads(1)
    print(
        f"{args.ticks} ticks per row, synthetic fresh telemetry, sends to a loopback sink; wall ms"
    )
    print(
        f"{'gap ms' if show_gap else '':>6} {'fleet':>5} {'policy':<18} "
        f"{'tick p50':>9} {'tick p99':>9} {'act p50':>8} "
        f"{'overhead p50':>12} {'cpu: tick p50':>13} {'act p50':>8}"
        + (f" {'old-enc tick p50':>16} {'old/new':>7}" if args.compare else "")
    )
    with tempfile.TemporaryDirectory() as tmp:
        runs = [
            (int(x), gap)
            for x in args.sizes.split(",")
            for _ in range(args.rounds)
            for gap in gaps
        ]
        for n, gap in runs:
            sc = _scenario(n, Path(tmp))
            name = args.policy if n == 5 or args.policy == "heuristic" else "heuristic"
            r = asyncio.run(
                _measure(
                    *(sc, name, args.ticks, args.profile, args.compare, args.stages),
                    *(gap, min(args.spin_ms, gap)),
                )
            )
            old = (
                f" {r['old_p50']:>16.3f} {r['old_p50'] / r['tick_p50']:>6.2f}x"
                if r["old_p50"] is not None
                else ""
            )
            print(
                f"{gap if show_gap else '':>6} {r['n']:>5} {r['policy'][:18]:<18} "
                f"{r['tick_p50']:>9.3f} {r['tick_p99']:>9.3f} "
                f"{r['act_p50']:>8.3f} {r['overhead_p50']:>12.3f} {r['tick_cpu_p50']:>13.3f} "
                f"{r['act_cpu_p50']:>8.3f}{old}",
                flush=True,
            )
            if args.profile:
                print(r["profile"])
            for label, ms in r.get("stages", {}).items():
                print(f"      {label:<34} {'-' if ms is None else f'{ms:.3f} ms CPU p50'}")


if __name__ == "__main__":
    main()
