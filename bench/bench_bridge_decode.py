"""Link-layer decode throughput beside raw pymavlink ``parse_buffer``, same bytes, one run.

The byte stream is what a fleet sends the bridge: per vehicle HEARTBEAT, GLOBAL_POSITION_INT,
ATTITUDE and LOCAL_POSITION_NED frames, one frame per datagram (as PX4 and the mock send
them). Rows:

- ``pymavlink parse_buffer``: one parser, every datagram through ``parse_buffer`` (the floor);
- ``MavLink.feed``: the link layer (per-address parser, counters, truncation check,
  dispatch to a no-op handler);
- ``MavLink.feed + registry``: plus the registry's dispatch and the ENU telemetry
  conversion (pymap3d) that the bridge runs on every position.

Usage: ``.venv/bin/python bench/bench_bridge_decode.py [--messages 200000]``
"""

from __future__ import annotations

import argparse
import time
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from swarmcore.clock import ScaledClock
from swarmcore.frames import enu_to_geodetic
from swarmcore.scenario import load_scenario
from swarmctl.link import MavLink
from swarmctl.registry import Registry
from swarmctl.telemetry import TelemetryStore


def _stream(n_msgs: int, n_vehicles: int) -> list[bytes]:
    sc = load_scenario("5v2")
    encs = [mavlink2.MAVLink(None, srcSystem=s, srcComponent=1) for s in range(1, n_vehicles + 1)]
    out: list[bytes] = []
    k = 0
    while len(out) < n_msgs:
        for i, enc in enumerate(encs):
            lat, lon, alt = enu_to_geodetic(10.0 * i, 5.0 * k % 300, 100.0, sc.origin)
            for msg in (
                enc.heartbeat_encode(2, 12, 129, 6 << 16, 4),
                enc.global_position_int_encode(
                    k,
                    round(lat * 1e7),
                    round(lon * 1e7),
                    round(alt * 1e3),
                    100000,
                    100,
                    200,
                    -30,
                    0,
                ),
                enc.attitude_encode(k, 0.1, -0.2, 1.0, 0, 0, 0),
                enc.local_position_ned_encode(k, 1.0, 2.0, -100.0, 1.0, 2.0, 0.3),
            ):
                out.append(bytes(msg.pack(enc)))
                enc.seq = (enc.seq + 1) % 256
        k += 1
    return out[:n_msgs]


def _raw(datagrams: list[bytes]) -> int:
    parser = mavlink2.MAVLink(None)
    parser.robust_parsing = True
    n = 0
    for d in datagrams:
        n += len(parser.parse_buffer(d) or ())
    return n


def _link(datagrams: list[bytes], handler: Any) -> int:
    link = MavLink("udpin:127.0.0.1:0", handler)
    addr = ("127.0.0.1", 14580)
    for d in datagrams:
        link.feed(d, addr, datagram=True)
    return link.stats.received


def _best(fn: Any, *args: Any, repeats: int) -> tuple[float, int]:
    best, count = float("inf"), 0
    for _ in range(repeats):
        t0 = time.perf_counter()
        count = fn(*args)
        best = min(best, time.perf_counter() - t0)
    return best, count


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--messages", type=int, default=200_000)
    ap.add_argument("--vehicles", type=int, default=7)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    data = _stream(args.messages, args.vehicles)
    ids = list(range(1, args.vehicles + 1))
    sc = load_scenario("5v2")

    def with_registry(datagrams: list[bytes]) -> int:
        tel = TelemetryStore(sc.origin, ids, [])
        reg = Registry(ids, [], clock=ScaledClock(1.0), telemetry=tel)
        return _link(datagrams, reg.handle)

    rows = [
        ("pymavlink parse_buffer", _best(_raw, data, repeats=args.repeats)),
        ("MavLink.feed", _best(_link, data, lambda m, link, a: None, repeats=args.repeats)),
        ("MavLink.feed + registry", _best(with_registry, data, repeats=args.repeats)),
    ]
    base = rows[0][1][0]
    print(
        f"decode: {args.messages} frames from {args.vehicles} vehicles, one per datagram, "
        f"best of {args.repeats}"
    )
    print(f"{'path':<26} {'msgs/s':>12} {'us/msg':>8} {'vs raw':>7}")
    for name, (secs, count) in rows:
        print(f"{name:<26} {count / secs:>12,.0f} {secs / count * 1e6:>8.2f} {base / secs:>7.2f}")


if __name__ == "__main__":
    main()
