"""Fly a stock ArduCopter or PX4 SITL fleet: pursuers from a cold boot against a straight intruder.

Issue 14's field check, for a machine that has built ArduCopter's or PX4's SITL (see
``deploy/SITL.md``; nothing in the product or ``make test`` needs it). Per seed:

1. One autopilot process per vehicle, from a cold boot, each homed on the ground below
   where the scenario's draw for the seed puts it: the pursuers below their deployment
   points, the intruder below its spawn point, all at the scenario origin's altitude.
   ArduCopter (``--arducopter``): ``arducopter -w`` (parameters wiped to the stock
   ``Tools/autotest/default_params/copter.parm``), every SERIAL0 to one shared
   ground-station port, the intruder's SERIAL1 to its own pilot; intruder system id 101.
   PX4 (``--px4``): ``px4 -i N`` with the SIH quadrotor (airframe 10040, no Gazebo) in a
   fresh working folder (stock parameters), its ground-station link on the shared port
   14550 as PX4 starts it, its onboard link (14540+N) to the intruder's pilot; system
   ids N+1, the intruder the last.
2. The intruder's pilot (pymavlink, a thread of this script): waits for its EKF, arms
   (ArduCopter: GUIDED and a take-off command; PX4: OFFBOARD on a position setpoint
   stream), climbs to its spawn altitude and hovers; when the bridge reports ``engaged``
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
    .venv/bin/python scripts/stock_sitl.py --px4 ~/PX4-Autopilot/build/px4_sitl_default/bin/px4 \\
        --seeds 0-4 --policy brnn --out /tmp/stock-px4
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
INTRUDER_PILOT_PORT = 14650  # ArduCopter: the intruder's SERIAL1
PX4_ONBOARD_PORT = 14540  # PX4 instance N's onboard link sends to 14540 + N
INTRUDER_SYSID = 101
COPTER_MODE_GUIDED = 4
MAV_CMD_SET_MESSAGE_INTERVAL = 511
MAV_CMD_COMPONENT_ARM_DISARM = 400
MAV_CMD_DO_SET_MODE = 176
MAV_CMD_NAV_TAKEOFF = 22
PX4_MAIN_MODE_OFFBOARD = 6  # px4_custom_mode.h, PX4_CUSTOM_MAIN_MODE_OFFBOARD
PX4_AIRFRAME_SIH_QUADX = 10040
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
    """The intruder's flight over its own link: climb, hover, then a straight run.

    ArduCopter flies it in GUIDED (arm, NAV_TAKEOFF, then position and velocity
    targets); PX4 in OFFBOARD, which needs the setpoint stream before the mode switch and
    without a gap after it (``COM_OF_LOSS_T``), so the pilot streams a setpoint every
    0.2 s from before arming to the end, and a heartbeat every second.
    """

    def __init__(
        self, url: str, autopilot: str, sysid: int, alt_m: float,
        course_ne: tuple[float, float], run_m: float, speed: float,
    ) -> None:
        super().__init__(daemon=True)
        self.url, self.autopilot, self.sysid = url, autopilot, sysid
        self.alt_m, self.course_ne, self.run_m, self.speed = alt_m, course_ne, run_m, speed
        self.ready = threading.Event()
        self.go = threading.Event()
        self.stop = threading.Event()
        self.log: list[str] = []
        self.error: str | None = None
        self._last_heartbeat = 0.0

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
        m.mav.command_long_send(self.sysid, 1, cmd, 0, *p)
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

    def _setpoint(self, m: Any, pos_ned: tuple[float, float, float] | None,
                  vel_ne: tuple[float, float] | None = None) -> None:
        """A position target (hold) or a horizontal velocity target at the cruise altitude."""
        from pymavlink import mavutil

        now = time.monotonic()
        if now - self._last_heartbeat >= 1.0:
            m.mav.heartbeat_send(mavutil.mavlink.MAV_TYPE_GCS,
                                 mavutil.mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
            self._last_heartbeat = now
        frame = mavutil.mavlink.MAV_FRAME_LOCAL_NED
        if vel_ne is None:
            assert pos_ned is not None
            m.mav.set_position_target_local_ned_send(
                0, self.sysid, 1, frame, 0b0000_1111_1111_1000,
                *pos_ned, 0, 0, 0, 0, 0, 0, 0, 0,
            )
        else:
            m.mav.set_position_target_local_ned_send(
                0, self.sysid, 1, frame, 0b0000_1111_1100_0111,
                0, 0, 0, vel_ne[0], vel_ne[1], 0, 0, 0, 0, 0, 0,
            )

    def _keep(self, m: Any, pos_ned: tuple[float, float, float]) -> None:
        """PX4's OFFBOARD stream while climbing and hovering; ArduCopter's GUIDED holds
        its take-off target by itself."""
        if self.autopilot == "px4":
            self._setpoint(m, pos_ned)

    def _arm_and_climb(self, m: Any, deadline: float) -> tuple[float, float]:
        """Armed and climbing to the spawn altitude; the (north, east) it holds."""
        p0 = self._local(m, 2)
        while p0 is None:
            p0 = self._local(m, 2)
        hold = (float(p0.x), float(p0.y), -self.alt_m)
        while True:  # pre-arm checks fail until the EKF has settled: retry
            if self.autopilot == "px4":
                for _ in range(10):  # OFFBOARD is refused before a setpoint stream
                    self._setpoint(m, hold)
                    time.sleep(0.1)
                self._command(m, MAV_CMD_DO_SET_MODE, 1, PX4_MAIN_MODE_OFFBOARD)
            else:
                self._command(m, MAV_CMD_DO_SET_MODE, 1, COPTER_MODE_GUIDED)
            if self._command(m, MAV_CMD_COMPONENT_ARM_DISARM, 1) == 0:
                break
            if time.monotonic() > deadline:
                raise RuntimeError(f"not armable ({self.autopilot}) within 180 s")
            for _ in range(10):
                self._keep(m, hold)
                time.sleep(0.2)
        self.say("armed")
        takeoff = self.autopilot == "px4" or self._command(
            m, MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, self.alt_m
        ) == 0
        if not takeoff:
            raise RuntimeError("take-off refused")
        return hold[0], hold[1]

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
        hold_n, hold_e = self._arm_and_climb(m, deadline)
        while not self.stop.is_set():
            self._keep(m, (hold_n, hold_e, -self.alt_m))
            p = self._local(m, 0.2)
            if p is not None and -p.z >= self.alt_m - 2.0:
                break
            time.sleep(0.2)
        self.say(f"at {self.alt_m:.0f} m")
        self.ready.set()
        while not self.go.wait(0.2):
            if self.stop.is_set():
                return
            self._keep(m, (hold_n, hold_e, -self.alt_m))
        start = self._local(m, 2)
        while start is None:
            start = self._local(m, 2)
        vn, ve = self.speed * self.course_ne[0], self.speed * self.course_ne[1]
        hold_n = start.x + self.run_m * self.course_ne[0]
        hold_e = start.y + self.run_m * self.course_ne[1]
        self.say(f"straight run, {self.run_m:.0f} m at {self.speed:.1f} m/s")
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
                self._setpoint(m, (hold_n, hold_e, -self.alt_m))
            else:
                self._setpoint(m, None, (vn, ve))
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


def _start_px4(
    binary: Path, instance: int, home: tuple[float, float, float], speedup: float, cwd: Path
) -> subprocess.Popen[bytes]:
    """PX4 with the SIH quadrotor, instance ``instance`` (system id ``instance + 1``), in a
    fresh working folder: stock parameters, as ``Tools/simulation/sitl_multiple_run.sh``
    starts an instance."""
    etc = binary.resolve().parents[1] / "etc"  # <px4>/build/px4_sitl_default/bin/px4
    cwd.mkdir(parents=True, exist_ok=True)
    env = os.environ | {
        "PX4_SYS_AUTOSTART": str(PX4_AIRFRAME_SIH_QUADX),
        "PX4_SIM_MODEL": "sihsim_quadx",
        "PX4_SIMULATOR": "sihsim",
        "PX4_HOME_LAT": f"{home[0]:.7f}",
        "PX4_HOME_LON": f"{home[1]:.7f}",
        "PX4_HOME_ALT": f"{home[2]:.2f}",
        "PX4_SIM_SPEED_FACTOR": f"{speedup:g}",
    }
    log = (cwd / "px4.log").open("wb")
    return subprocess.Popen(
        [str(binary), "-i", str(instance), "-d", str(etc)],
        cwd=cwd, env=env, stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT,
    )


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
    px4 = args.px4 is not None
    intruder = sc.n_pursuers + 1 if px4 else INTRUDER_SYSID
    homes = [p_dep[i] for i in range(sc.n_pursuers)] + [e_spawn]
    for i, (sysid, xy) in enumerate(zip([*pursuers, intruder], homes, strict=True)):
        lat, lon, _ = enu_to_geodetic(float(xy[0]), float(xy[1]), 0.0, sc.origin)
        if px4:
            procs.append(_start_px4(args.px4, i, (lat, lon, ground), args.sitl_speedup,
                                    out / f"sitl-{sysid}"))
        else:
            serial1 = (f"udpclient:127.0.0.1:{INTRUDER_PILOT_PORT}"
                       if sysid == intruder else None)
            procs.append(_start_sitl(args.arducopter, i, sysid, (lat, lon, ground),
                                     args.sitl_speedup, out / f"sitl-{sysid}", serial1))
    pilot_port = PX4_ONBOARD_PORT + sc.n_pursuers if px4 else INTRUDER_PILOT_PORT
    course = e_exit[:2] - e_spawn[:2]
    run_m = max(0.0, float(np.linalg.norm(course)) - HOVER_MARGIN_M)
    course_en = course / max(float(np.linalg.norm(course)), 1e-9)
    pilot = IntruderPilot(
        f"udpin:127.0.0.1:{pilot_port}", "px4" if px4 else "ardupilot", intruder,
        float(e_spawn[2]),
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
            "targets": [intruder],
            "takeoff": True,
            "drag_ff": args.drag_ff,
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
    which = ap.add_mutually_exclusive_group(required=True)
    which.add_argument("--arducopter", type=Path, help="build/sitl/bin/arducopter")
    which.add_argument("--px4", type=Path, help="build/px4_sitl_default/bin/px4 (SIH)")
    ap.add_argument("--scenario", default="3v1-fan")
    ap.add_argument("--policy", default="brnn")
    ap.add_argument(
        "--drag-ff", action="store_true", help="the bridge's drag compensation (off unless given)"
    )
    ap.add_argument("--seeds", default="0-4", help="N, N-M or a comma list")
    ap.add_argument("--intruder-speed", type=float, default=8.0, help="m/s")
    ap.add_argument("--sitl-speedup", type=float, default=1.0)
    ap.add_argument("--out", type=Path, default=Path("stock-sitl"))
    ap.add_argument("--no-netns", action="store_true", help="do not unshare the network")
    args = ap.parse_args()
    binary, flag = (args.px4, "--px4") if args.px4 else (args.arducopter, "--arducopter")
    if not binary.is_file():
        raise SystemExit(f"{flag}: no such binary {binary}")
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
    autopilot = "PX4 SIH" if args.px4 else "ArduCopter"
    label = args.policy + ("+drag-ff" if args.drag_ff else "")
    print(f"{label} on {args.scenario}, {autopilot}: {caught} of {len(rows)} captured")


def _quote(s: str) -> str:
    import shlex

    return shlex.quote(s)


if __name__ == "__main__":
    main()
