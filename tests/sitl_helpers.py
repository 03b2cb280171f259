"""Helpers of the mock SITL tests: free loopback ports and a pymavlink GCS in asyncio.

The GCS is pymavlink's own ``mavutil`` connection (a real client), polled without
blocking so the mock, running in the same event loop, keeps flying while a test waits.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import os
import socket
import time
from collections.abc import AsyncIterator, Callable
from typing import Any

os.environ.setdefault("MAVLINK20", "1")

from pymavlink import mavutil

PX4_LOITER = (4 << 16) | (3 << 24)
PX4_OFFBOARD = 6 << 16
#: MAV_RESULT_TEMPORARILY_REJECTED
TEMPORARILY_REJECTED = 1


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Gcs:
    """A ``mavutil`` ``udpin`` connection on a free loopback port."""

    def __init__(self, port: int | None = None) -> None:
        self.port = port or free_udp_port()
        self.conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{self.port}", source_system=255)
        # The machine is shared: a stalled test process must not lose datagrams.
        self.conn.port.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)

    @property
    def mav(self) -> Any:
        # Not cached: mavutil swaps its encoder when it switches to MAVLink 2.
        return self.conn.mav

    def close(self) -> None:
        self.conn.close()

    async def recv_until(self, pred: Callable[[object], bool], timeout_s: float = 20.0) -> object:
        """The first message for which ``pred`` holds, within ``timeout_s`` wall seconds
        (patient: a condition, and a loaded host stalls both the mock and this client)."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            msg = self.conn.recv_match(blocking=False)
            if msg is None:
                await asyncio.sleep(0.002)
                continue
            if msg.get_type() != "BAD_DATA" and pred(msg):
                return msg
        raise AssertionError(f"no matching message within {timeout_s} s")

    async def collect(self, wall_s: float) -> list[object]:
        """Every message received during ``wall_s`` seconds."""
        out = []
        deadline = time.monotonic() + wall_s
        while time.monotonic() < deadline:
            msg = self.conn.recv_match(blocking=False)
            if msg is None:
                await asyncio.sleep(0.002)
            elif msg.get_type() != "BAD_DATA":
                out.append(msg)
        return out

    def drain(self) -> list[object]:
        """Every message already in the socket (read until it is empty, no waiting)."""
        out = []
        while (msg := self.conn.recv_match(blocking=False)) is not None:
            if msg.get_type() != "BAD_DATA":
                out.append(msg)
        return out

    async def command(
        self, sysid: int, command: int, *params: float, timeout_s: float = 20.0
    ) -> int:
        """Send a COMMAND_LONG and return the COMMAND_ACK's result."""
        p = [*params, *([0.0] * (7 - len(params)))]
        self.mav.command_long_send(sysid, 1, command, 0, *p)
        ack = await self.recv_until(
            lambda m: (
                m.get_type() == "COMMAND_ACK"
                and m.get_srcSystem() == sysid
                and m.command == command
            ),
            timeout_s,
        )
        return int(ack.result)  # type: ignore[attr-defined]

    async def command_retrying(
        self, sysid: int, command: int, *params: float, tries: int = 20
    ) -> int:
        """``command``, sent again while it is answered MAV_RESULT_TEMPORARILY_REJECTED,
        as a real ground station retries (PX4 refuses OFFBOARD until it has fresh
        setpoints: this client streams them in wall time against a scaled clock, so a
        loaded host can stall the stream past their 0.5 simulated seconds). Returns the
        last result."""
        result = -1
        for _ in range(tries):
            result = await self.command(sysid, command, *params)
            if result != TEMPORARILY_REJECTED:
                return result
            await asyncio.sleep(0.05)
        return result

    async def wait_heartbeat(self, sysid: int, timeout_s: float = 20.0) -> object:
        return await self.recv_until(
            lambda m: m.get_type() == "HEARTBEAT" and m.get_srcSystem() == sysid, timeout_s
        )


async def sim_sleep(sitl: Any, sim_s: float, timeout_s: float = 120.0) -> None:
    """Wait until the mock's world has run ``sim_s`` more simulated seconds of its own
    steps: a condition on the simulation, not a wall-clock sleep, so a slow host makes
    the wait longer, never the flight shorter."""
    target = sitl.steps_run + max(1, round(sim_s / sitl.world.dt_s))
    deadline = time.monotonic() + timeout_s
    while sitl.steps_run < target:
        if time.monotonic() > deadline:
            raise AssertionError(f"the mock ran no {sim_s} s of steps in {timeout_s} s")
        await asyncio.sleep(0.005)


def q_from_euler_ned(roll_rad: float, pitch_rad: float, yaw_rad: float) -> list[float]:
    """ZYX Euler angles (NED/FRD) to a (w, x, y, z) quaternion: written here, not
    taken from ``swarmcore.frames``, so the frame test checks the mock independently."""
    cr, sr = math.cos(roll_rad / 2), math.sin(roll_rad / 2)
    cp, sp = math.cos(pitch_rad / 2), math.sin(pitch_rad / 2)
    cy, sy = math.cos(yaw_rad / 2), math.sin(yaw_rad / 2)
    return [
        cr * cp * cy + sr * sp * sy,
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
    ]


async def stream_attitude(
    gcs: Gcs, sysid: int, q: list[float], thrust: float, period_s: float = 0.02, clock: Any = None
) -> None:
    """Send SET_ATTITUDE_TARGET (body rates ignored) until cancelled: every ``period_s``
    wall seconds, or with ``clock`` (the mock's) every ``period_s`` simulated seconds, so
    on a lockstep clock the stream keeps up with simulated time however slow the host."""
    while True:
        gcs.mav.set_attitude_target_send(0, sysid, 1, 0b0000_0111, q, 0.0, 0.0, 0.0, thrust)
        if clock is None:
            await asyncio.sleep(period_s)
        else:
            await clock.sleep(period_s)


#: simulated seconds between the setpoints a client streams on the mock's clock
SIM_SETPOINT_PERIOD_S = 0.1


@contextlib.asynccontextmanager
async def lockstep_fleet(
    scenario: Any, *, seed: int = 0, max_speedup: float = 5.0, **sitl_kw: Any
) -> AsyncIterator[tuple[Any, Gcs]]:
    """A mock fleet of ``scenario`` (a name or a Scenario) on a paced lockstep clock (at
    most ``max_speedup`` times real time) sending to a fresh GCS, after pursuer 1's first
    heartbeat: ``(sitl, gcs)``.

    The pymavlink client is no lockstep endpoint, so simulated time does not wait for
    it; what it must keep up with (a setpoint stream) it times on ``sitl.clock``
    (:func:`stream_attitude`'s ``clock``). A slow host then slows simulated time down
    instead of starving the stream or dropping telemetry slots."""
    from sitl_mock.mavlink import MockSitl
    from swarmcore import load_scenario
    from swarmcore.clock import VirtualClock

    clock = VirtualClock(max_speedup=max_speedup)
    gcs = Gcs()
    try:
        async with MockSitl(
            load_scenario(scenario) if isinstance(scenario, str) else scenario,
            seed=seed,
            clock=clock,
            gcs=("127.0.0.1", gcs.port),
            **sitl_kw,
        ) as sitl:
            clock.start()
            try:
                await gcs.wait_heartbeat(1)
                yield sitl, gcs
            finally:
                await clock.stop()
    finally:
        gcs.close()
