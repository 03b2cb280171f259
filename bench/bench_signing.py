"""What MAVLink 2 signing costs per frame (``swarmcore.signing``), beside its baselines.

Measured in one run on this CPU, for a GLOBAL_POSITION_INT and a SET_ATTITUDE_TARGET:

- send side: pymavlink ``pack`` unsigned (baseline) vs ``Signer.pack`` (pymavlink signs,
  we supply the timestamp) vs ``Signer.sign_frame`` (our own implementation);
- receive side: pymavlink parse of the unsigned frame (baseline) vs parse of the signed
  frame + ``Verifier.check`` (what the mock's links do with signing on).

It then prints the share of one core that signing would take for the 5v2 mock's
telemetry (its default streams) at a few speedups.

Usage: ``.venv/bin/python bench/bench_signing.py [--frames 20000]``
"""

from __future__ import annotations

import argparse
import os
import time
from collections.abc import Callable
from typing import Any

os.environ.setdefault("MAVLINK20", "1")


def _rate(fn: Callable[[int], object], n: int) -> float:
    """Frames per second of ``fn(i)``, best of three runs (the machine is shared)."""
    best = float("inf")
    for _ in range(3):
        t = time.perf_counter()
        for i in range(n):
            fn(i)
        best = min(best, time.perf_counter() - t)
    return n / best


def _measure(name: str, msg: Any, cfg: Any, n: int) -> dict[str, float]:
    from sitl_mock.mavlink.dialect import mavlink
    from swarmcore.signing import Signer, Verifier

    mav = mavlink.MAVLink(None, 1, 1)
    signer = Signer(cfg)
    unsigned = bytes(msg.pack(mav))
    verifier = Verifier(cfg)
    parser = mavlink.MAVLink(None)
    it = iter([signer.sign_frame(unsigned) for _ in range(3 * n + 1)])

    def parse_verify(i: int) -> None:
        for m in parser.parse_buffer(next(it)) or []:
            verifier.check(m.get_msgbuf())

    groups: list[dict[str, Callable[[int], object]]] = [
        {
            "pack, unsigned (baseline)": lambda i: msg.pack(mav),
            "Signer.pack (pymavlink signs)": lambda i: signer.pack(msg, mav),
            "sign_frame, packed frame (ours)": lambda i: signer.sign_frame(unsigned),
        },
        {
            "parse, unsigned (baseline)": lambda i: parser.parse_buffer(unsigned),
            "parse signed + Verifier.check": parse_verify,
        },
    ]
    out = {}
    for group in groups:
        base = None
        for op, fn in group.items():
            r = _rate(fn, n)
            base = base or r
            print(f"{name:<22}{op:<34}{r:>12.0f}{1e6 / r:>10.1f}{base / r:>11.2f}")
            out[f"{name}:{op}"] = 1e6 / r
    if verifier.counters.accepted != 3 * n:
        raise RuntimeError(f"the verifier refused genuine frames: {verifier.counters}")
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--frames", type=int, default=20000)
    args = ap.parse_args()
    n = args.frames

    from sitl_mock.mavlink import DEFAULT_EVADER_RATES_HZ, DEFAULT_PURSUER_RATES_HZ
    from sitl_mock.mavlink.dialect import mavlink
    from swarmcore.scenario import load_scenario
    from swarmcore.signing import SigningConfig

    cfg = SigningConfig(bytes(range(32)), 1)
    samples = {
        "GLOBAL_POSITION_INT": mavlink.MAVLink_global_position_int_message(
            1, 473977418, 85455939, 488000, 50000, 120, -340, 10, 9000
        ),
        "SET_ATTITUDE_TARGET": mavlink.MAVLink_set_attitude_target_message(
            1, 1, 1, 7, [0.96, 0.1, 0.2, 0.1], 0, 0, 0, 0.55
        ),
    }
    print(f"cpu: {os.cpu_count()} cores, load average {os.getloadavg()[0]:.2f}; {n} frames x3")
    print(f"{'message':<22}{'operation':<34}{'frames/s':>12}{'us/frame':>10}{'x baseline':>11}")
    costs_us: dict[str, float] = {}
    for name, msg in samples.items():
        costs_us.update(_measure(name, msg, cfg, n))

    sc = load_scenario("5v2")
    per_sim_s = sc.n_pursuers * sum(DEFAULT_PURSUER_RATES_HZ.values()) + sc.n_evaders * sum(
        DEFAULT_EVADER_RATES_HZ.values()
    )
    extra_us = (
        costs_us["GLOBAL_POSITION_INT:Signer.pack (pymavlink signs)"]
        - costs_us["GLOBAL_POSITION_INT:pack, unsigned (baseline)"]
    )
    print(f"5v2 mock telemetry: {per_sim_s:.0f} frames per simulated second")
    for speedup in (1, 10, 30, 100):
        share = per_sim_s * speedup * extra_us * 1e-6
        print(f"  speedup {speedup:>3}: signing adds {100 * share:.1f} % of one core")


if __name__ == "__main__":
    main()
