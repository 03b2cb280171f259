"""Fly a stock ArduCopter SITL fleet: pursuers from a cold boot against a straight intruder.

Issue 14's field check, for a machine that has built ArduCopter's SITL (see
``deploy/SITL.md``; nothing in the product or ``make test`` needs it). Per seed:

1. One ``arducopter`` process per vehicle, from a cold boot (``-w``: parameters wiped
   to the stock defaults, ``Tools/autotest/default_params/copter.parm``), each homed on
   the ground below where the scenario's draw for the seed puts it: the pursuers below
   their deployment points, the intruder below its spawn point, all at the scenario
   origin's altitude. Every SERIAL0 goes to one shared ground-station port, as a real
   radio network's would; the intruder's SERIAL1 goes to its own pilot (below).
2. The intruder's pilot (pymavlink, a thread of this script): waits for its EKF, arms in
   GUIDED, climbs to its spawn altitude and hovers; when the bridge reports ``engaged``
   it flies a fixed course at ``--intruder-speed`` (8 m/s) toward its exit on the rim and
   holds a point 10 m inside it (``swarmcore.evader``'s ``straight``, which the
   pursuers must still catch): a non-cooperative intruder that ignores them.
3. The bridge (``swarmctl.flight.fly``, as ``swarmctl engage --connect udpin:... --live
   --takeoff`` does): discovery, stream requests, the boot wait, arming, take-off and
   flight to the deployment, then the policy at the control rate until a capture or the
   scenario's time limit.

Printed: per seed the outcome, capture time, closest approach, the start-up phases'
times and the measured stream rates; written under ``--out``: each seed's result.json,
tlog and the SITL logs. Every instance binds 0.0.0.0, so the script re-runs itself in a
private network namespace (``unshare -n``; root) unless ``--no-netns``.

    .venv/bin/python scripts/stock_sitl.py --arducopter ~/ardupilot/build/sitl/bin/arducopter \\
        --seeds 0-4 --policy brnn --out /tmp/stock-sitl
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import os
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

GCS_PORT = 14550
INTRUDER_PILOT_PORT = 14650
INTRUDER_SYSID = 101
COPTER_MODE_GUIDED = 4
MAV_CMD_SET_MESSAGE_INTERVAL = 511
MAV_CMD_COMPONENT_ARM_DISARM = 400
MAV_CMD_DO_SET_MODE = 176
MAV_CMD_NAV_TAKEOFF = 22
HOVER_MARGIN_M = 10.0  # swarmcore.evader.HOVER_MARGIN_M: the hold point inside the rim
BRAKE_M = 25.0  # the straight run hands over to the hold point this far before it


def _seeds(text: str) -> list[int]:
    out: list[int] = []
    for part in text.split(","):
        lo, _, hi = part.partition("-")
        try:
            a, b = int(lo), int(hi or lo)
        except ValueError:
            raise SystemExit(f"--seeds: expected N, N-M or a comma list, got {text!r}") from None
        out.extend(range(a, b + 1))
    return out


class IntruderPilot(threading.Thread):
    """GUIDED flight of the intruder over its own link: climb, hover, then a straight run."""

    def __init__(
        self, url: str, alt_m: float, course_ne: tuple[float, float], run_m: float, speed: float
    ) -> None:
        super().__init__(daemon=True)
        self.url, self.alt_m, self.course_ne, self.run_m, self.speed = (
            url, alt_m, course_ne, run_m, speed
        )
        self.ready = threading.Event()
        self.go = threading.Event()
        self.stop = threading.Event()
        self.log: list[str] = []
        self.error: str | None = None

    def say(self, text: str) -> None:
        self.log.append(f"{time.monotonic():.1f} {text}")

    def run(self) -> None:
        try:
            self._fly()
        except Exception as exc:  # reported in the result, not raised in a thread
            self.error = f"{type(exc).__name__}: {exc}"
            self.say(self.error)

    def _command(self, m: Any, cmd: int, *params: float) -> int | None:
        p = [*params, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0][:7]
        m.mav.command_long_send(INTRUDER_SYSID, 1, cmd, 0, *p)
        ack = m.recv_match(type="COMMAND_ACK", blocking=True, timeout=3)
        while ack is not None and ack.command != cmd:
            ack = m.recv_match(type="COMMAND_ACK", blocking=True, timeout=3)
        return None if ack is None else int(ack.result)

    def _local(self, m: Any, timeout: float) -> Any:
        """The newest LOCAL_POSITION_NED: everything queued is read, so a slow loop never
        steers by a stale position (waits up to ``timeout`` when none is queued)."""
        latest = None
        while (msg := m.recv_match(type="LOCAL_POSITION_NED", blocking=False)) is not None:
            latest = msg
        if latest is None:
            latest = m.recv_match(type="LOCAL_POSITION_NED", blocking=True, timeout=timeout)
        return latest

    def _fly(self) -> None:
        from pymavlink import mavutil

        m = mavutil.mavlink_connection(self.url, source_system=245, dialect="common")
        if m.wait_heartbeat(timeout=60) is None:
            raise RuntimeError("no heartbeat from the intruder")
        for msg_id in (32, 33):  # LOCAL_POSITION_NED, GLOBAL_POSITION_INT at 5 Hz
            self._command(m, MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, 200_000)
        deadline = time.monotonic() + 180
        while self._local(m, 2) is None:
            if time.monotonic() > deadline:
                raise RuntimeError("no LOCAL_POSITION_NED in 180 s (EKF without an origin)")
            self._command(m, MAV_CMD_SET_MESSAGE_INTERVAL, 32, 200_000)
        self.say("EKF position")
        while True:  # pre-arm checks fail until the EKF has settled: retry
            self._command(m, MAV_CMD_DO_SET_MODE, 1, COPTER_MODE_GUIDED)
            if self._command(m, MAV_CMD_COMPONENT_ARM_DISARM, 1) == 0:
                break
            if time.monotonic() > deadline:
                raise RuntimeError("not armable in GUIDED within 180 s")
            time.sleep(2)
        self.say("armed")
        if self._command(m, MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, self.alt_m) != 0:
            raise RuntimeError("take-off refused")
        while not self.stop.is_set():
            p = self._local(m, 2)
            if p is not None and -p.z >= self.alt_m - 2.0:
                break
        self.say(f"at {self.alt_m:.0f} m")
        self.ready.set()
        while not self.go.wait(0.5):
            if self.stop.is_set():
                return
        start = self._local(m, 2)
        while start is None:
            start = self._local(m, 2)
        vn, ve = self.speed * self.course_ne[0], self.speed * self.course_ne[1]
        hold_n = start.x + self.run_m * self.course_ne[0]
        hold_e = start.y + self.run_m * self.course_ne[1]
        self.say(f"straight run, {self.run_m:.0f} m at {self.speed:.1f} m/s")
        frame = mavutil.mavlink.MAV_FRAME_LOCAL_NED
        velocity_only, position_only = 0b0000_1111_1100_0111, 0b0000_1111_1111_1000
        holding = False
        while not self.stop.is_set():
            p = self._local(m, 0.2)
            if p is not None and not holding:
                # Hand over to a position target BRAKE_M short of the hold point: at
                # 8 m/s, ArduCopter's deceleration (WPNAV_ACCEL 2.5 m/s2) needs 13 m, and a
                # velocity stream that stops at the point overshoots it past the rim.
                travelled = math.hypot(p.x - start.x, p.y - start.y)
                holding = travelled >= self.run_m - BRAKE_M
                if holding:
                    self.say(f"holding inside the rim, after {travelled:.0f} m")
            if holding:
                m.mav.set_position_target_local_ned_send(
                    0, INTRUDER_SYSID, 1, frame, position_only,
                    hold_n, hold_e, -self.alt_m, 0, 0, 0, 0, 0, 0, 0, 0,
                )
            else:
                m.mav.set_position_target_local_ned_send(
                    0, INTRUDER_SYSID, 1, frame, velocity_only,
                    0, 0, 0, vn, ve, 0, 0, 0, 0, 0, 0,
                )
            time.sleep(0.2)


def _homes(scenario: Any, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pursuer deployment (Np, 3), intruder spawn (3,) and exit (3,), ENU metres."""
    from swarmcore.world import BatchedWorld

    w = BatchedWorld(scenario, 1, seed=seed)
    return (
        w.p_pos[0].double().numpy(),
        w.e_pos[0, 0].double().numpy(),
        w.e_exit[0, 0].double().numpy(),
    )


def _start_sitl(
    binary: Path, instance: int, sysid: int, home: tuple[float, float, float], speedup: float,
    cwd: Path, serial1: str | None,
) -> subprocess.Popen[bytes]:
    root = binary.resolve().parents[3]  # <ardupilot>/build/sitl/bin/arducopter
    defaults = root / "Tools" / "autotest" / "default_params" / "copter.parm"
    cwd.mkdir(parents=True, exist_ok=True)
    cmd = [
        str(binary), "--model", "+", "--speedup", str(speedup), "-I", str(instance), "-w",
        "--defaults", str(defaults), "--home", f"{home[0]:.7f},{home[1]:.7f},{home[2]:.2f},0",
        "--serial0", f"udpclient:127.0.0.1:{GCS_PORT}", "--sysid", str(sysid),
    ]
    if serial1:
        cmd += ["--serial1", serial1]
    log = (cwd / "sitl.log").open("wb")
    return subprocess.Popen(cmd, cwd=cwd, stdout=log, stderr=subprocess.STDOUT)


def _closest_m(result: Any) -> float:
    best = math.inf
    for _t, p, e in result.trajectory:
        d = np.linalg.norm(np.asarray(p)[:, None, :] - np.asarray(e)[None, :, :], axis=-1)
        best = min(best, float(d.min()))
    return best


async def _fly_seed(args: argparse.Namespace, seed: int, out: Path) -> dict[str, Any]:
    import torch

    from policy.registry import resolve_policy
    from swarmcore.frames import enu_to_geodetic
    from swarmcore.scenario import load_scenario
    from swarmctl.flight import fly
    from swarmctl.record import TlogWriter
    from swarmctl.spec import EngagementSpec

    torch.set_num_threads(1)
    sc = load_scenario(args.scenario)
    p_dep, e_spawn, e_exit = _homes(sc, seed)
    ground = sc.origin.alt_m
    procs: list[subprocess.Popen[bytes]] = []
    pursuers = list(range(1, sc.n_pursuers + 1))
    for i, sysid in enumerate(pursuers):
        lat, lon, _ = enu_to_geodetic(float(p_dep[i, 0]), float(p_dep[i, 1]), 0.0, sc.origin)
        procs.append(
            _start_sitl(args.arducopter, i, sysid, (lat, lon, ground), args.sitl_speedup,
                        out / f"sitl-{sysid}", None)
        )
    lat, lon, _ = enu_to_geodetic(float(e_spawn[0]), float(e_spawn[1]), 0.0, sc.origin)
    procs.append(
        _start_sitl(args.arducopter, len(pursuers), INTRUDER_SYSID, (lat, lon, ground),
                    args.sitl_speedup, out / f"sitl-{INTRUDER_SYSID}",
                    f"udpclient:127.0.0.1:{INTRUDER_PILOT_PORT}")
    )
    course = e_exit[:2] - e_spawn[:2]
    run_m = max(0.0, float(np.linalg.norm(course)) - HOVER_MARGIN_M)
    course_en = course / max(float(np.linalg.norm(course)), 1e-9)
    pilot = IntruderPilot(
        f"udpin:127.0.0.1:{INTRUDER_PILOT_PORT}", float(e_spawn[2]),
        (float(course_en[1]), float(course_en[0])), run_m, args.intruder_speed,
    )
    pilot.start()
    t0 = time.monotonic()
    phases: dict[str, float] = {}

    def on_event(ev: Any) -> None:
        phases.setdefault(ev.kind, round(time.monotonic() - t0, 1))
        if ev.kind == "engaged":
            threading.Thread(target=_go_when_ready, args=(pilot,), daemon=True).start()

    plan = EngagementSpec.build({
        "scenario": args.scenario,
        "policy": args.policy,
        "seed": seed,
        "record_dir": str(out),
        "vehicles": {
            "connect": [f"udpin:127.0.0.1:{GCS_PORT}"],
            "live": True,
            "pursuers": pursuers,
            "targets": [INTRUDER_SYSID],
            "takeoff": True,
        },
    }).resolve()
    policy = resolve_policy(plan.policy, sc)
    tlog = TlogWriter(out / "engagement.tlog")
    try:
        result = await fly(plan, policy, recorder=tlog, on_event=on_event)
    finally:
        tlog.close()
        pilot.stop.set()
        for p in procs:
            p.terminate()
        for p in procs:
            try:
                p.wait(10)
            except subprocess.TimeoutExpired:
                p.kill()
    doc = result.as_dict()
    (out / "result.json").write_text(json.dumps(doc, indent=1, default=str), encoding="utf-8")
    capture = [e.get("captured_at_s") for e in doc.get("evaders", [])]
    return {
        "seed": seed,
        "outcome": doc["outcome"],
        "reason": doc["reason"],
        "capture_s": capture,
        "closest_m": round(_closest_m(result), 1),
        "duration_s": doc["duration_s"],
        "phases_wall_s": phases,
        "deadline_misses": doc.get("loop", {}).get("deadline_misses"),
        "intruder": pilot.log + ([f"error: {pilot.error}"] if pilot.error else []),
        "streams": doc.get("streams", {}),
    }


def _go_when_ready(pilot: IntruderPilot) -> None:
    pilot.ready.wait(300)
    pilot.go.set()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--arducopter", type=Path, required=True, help="build/sitl/bin/arducopter")
    ap.add_argument("--scenario", default="3v1-fan")
    ap.add_argument("--policy", default="brnn")
    ap.add_argument("--seeds", default="0-4", help="N, N-M or a comma list")
    ap.add_argument("--intruder-speed", type=float, default=8.0, help="m/s")
    ap.add_argument("--sitl-speedup", type=float, default=1.0)
    ap.add_argument("--out", type=Path, default=Path("stock-sitl"))
    ap.add_argument("--no-netns", action="store_true", help="do not unshare the network")
    args = ap.parse_args()
    if not args.arducopter.is_file():
        raise SystemExit(f"--arducopter: no such binary {args.arducopter}")
    if not args.no_netns and os.environ.get("SWARMCTL_STOCK_NETNS") != "1":
        if shutil.which("unshare") is None:
            raise SystemExit("unshare not found: run as root with util-linux, or --no-netns")
        env = os.environ | {"SWARMCTL_STOCK_NETNS": "1"}
        inner = " ".join(map(_quote, [sys.executable, *sys.argv]))
        raise SystemExit(subprocess.call(
            ["unshare", "-n", "--", "bash", "-c", f"ip link set lo up && exec {inner}"], env=env
        ))
    seeds = _seeds(args.seeds)
    rows = []
    for seed in seeds:
        out = args.out / f"seed-{seed}"
        out.mkdir(parents=True, exist_ok=True)
        t = time.monotonic()
        row = asyncio.run(_fly_seed(args, seed, out))
        row["wall_s"] = round(time.monotonic() - t, 1)
        rows.append(row)
        print(json.dumps({k: v for k, v in row.items() if k != "streams"}), flush=True)
    (args.out / "summary.json").write_text(json.dumps(rows, indent=1), encoding="utf-8")
    caught = sum(r["outcome"] == "captured" for r in rows)
    print(f"{args.policy} on {args.scenario}: {caught} of {len(rows)} captured")


def _quote(s: str) -> str:
    import shlex

    return shlex.quote(s)


if __name__ == "__main__":
    main()
