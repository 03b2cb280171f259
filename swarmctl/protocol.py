"""Vehicle commands: COMMAND_LONG with the COMMAND_ACK it expects, parameters, modes.

Every request registers the reply it expects *before* sending, then waits a bounded
time per attempt and retries a bounded number of times (COMMAND_LONG's
``confirmation`` counts the retransmissions, as the spec asks). A NACK is a
:class:`CommandRejected`, silence a :class:`CommandTimeout`. Timeouts are in simulated
seconds (they concern the vehicles, which run on the shared clock) with a wall-clock
floor so a fast ``--speedup`` cannot starve a reply of its round trip.
"""

from __future__ import annotations

import asyncio
import math

from swarmctl.autopilots.base import ModeCommand
from swarmctl.errors import CommandRejected, CommandTimeout, ParamError
from swarmctl.link import mavlink2
from swarmctl.mavtypes import CommandAck, MavMessage, ParamValue
from swarmctl.registry import Registry, Vehicle

__all__ = [
    "CommandPolicy",
    "arm",
    "confirm_mode",
    "disarm",
    "read_param",
    "send_command",
    "send_position_target",
    "set_mode",
    "set_param",
]

MAV_RESULT_ACCEPTED = 0
MAV_RESULT_IN_PROGRESS = 5
MAV_RESULT_TEMPORARILY_REJECTED = mavlink2.MAV_RESULT_TEMPORARILY_REJECTED
#: How long an arming request refused as TEMPORARILY_REJECTED is retried (vehicle seconds).
ARM_RETRY_S = 30.0
MIN_WALL_TIMEOUT_S = 0.3
MAV_PARAM_TYPE_REAL32 = 9
MAV_PARAM_TYPE_INT32 = 6
MAV_FRAME_GLOBAL_INT = 5  # SET_POSITION_TARGET_GLOBAL_INT altitude: AMSL
# SET_POSITION_TARGET_*: use x, y, z only (ignore velocity, acceleration, yaw, yaw rate).
POSITION_ONLY_TYPE_MASK = 8 | 16 | 32 | 64 | 128 | 256 | 1024 | 2048


class CommandPolicy:
    """Per-attempt timeout (simulated s) and attempts for commands and parameters."""

    def __init__(self, *, timeout_s: float = 1.0, attempts: int = 3) -> None:
        if attempts < 1 or not timeout_s > 0:
            raise ValueError("attempts must be >= 1 and timeout_s > 0")
        self.timeout_s = timeout_s
        self.attempts = attempts


def _result_name(result: int) -> str:
    entry = mavlink2.enums["MAV_RESULT"].get(result)
    return entry.name if entry is not None else f"RESULT_{result}"


async def send_command(
    registry: Registry,
    vehicle: Vehicle,
    command: int,
    params: tuple[float, ...] = (),
    *,
    policy: CommandPolicy | None = None,
) -> CommandAck:
    """Send COMMAND_LONG and return its ACCEPTED COMMAND_ACK."""
    pol = policy or CommandPolicy()
    p = [float(x) for x in params] + [0.0] * (7 - len(params))
    key = (vehicle.sysid, command)
    loop = asyncio.get_running_loop()
    try:
        for attempt in range(pol.attempts):
            fut: asyncio.Future[CommandAck] = loop.create_future()
            registry.ack_waiters[key] = fut
            vehicle.send(
                vehicle.link.mav.command_long_encode(
                    vehicle.sysid, vehicle.compid, command, attempt, *p
                )
            )
            try:
                async with registry.clock.timeout(pol.timeout_s, min_wall_s=MIN_WALL_TIMEOUT_S):
                    ack = await fut
                    while ack.result == MAV_RESULT_IN_PROGRESS:
                        fut = loop.create_future()
                        registry.ack_waiters[key] = fut
                        ack = await fut
            except TimeoutError:
                continue
            if ack.result != MAV_RESULT_ACCEPTED:
                raise CommandRejected(vehicle.sysid, command, ack.result, _result_name(ack.result))
            return ack
    finally:
        registry.ack_waiters.pop(key, None)
    raise CommandTimeout(vehicle.sysid, command, pol.attempts)


async def confirm_mode(
    registry: Registry, vehicle: Vehicle, mode: ModeCommand, *, timeout_s: float = 3.0
) -> bool:
    """Wait until the heartbeat reports ``mode`` (simulated seconds)."""
    try:
        async with registry.clock.timeout(timeout_s, min_wall_s=MIN_WALL_TIMEOUT_S):
            while vehicle.custom_mode != mode.custom_mode:
                await registry.wait_change(None)
    except TimeoutError:
        pass
    return vehicle.custom_mode == mode.custom_mode


async def set_mode(
    registry: Registry, vehicle: Vehicle, mode: ModeCommand, *, policy: CommandPolicy | None = None
) -> None:
    """MAV_CMD_DO_SET_MODE, acknowledged, then confirmed in the heartbeat."""
    pol = policy or CommandPolicy()
    cmd = mavlink2.MAV_CMD_DO_SET_MODE
    for _ in range(pol.attempts):
        await send_command(
            registry, vehicle, cmd, (mode.param1_base_mode, mode.param2, mode.param3), policy=pol
        )
        if await confirm_mode(registry, vehicle, mode, timeout_s=max(3 * pol.timeout_s, 2.0)):
            return
    raise CommandTimeout(vehicle.sysid, cmd, pol.attempts, what=f"heartbeat confirming {mode.name}")


async def arm(
    registry: Registry,
    vehicle: Vehicle,
    *,
    policy: CommandPolicy | None = None,
    retry_s: float = ARM_RETRY_S,
) -> None:
    """MAV_CMD_COMPONENT_ARM_DISARM(1), acknowledged, then confirmed in the heartbeat.

    A TEMPORARILY_REJECTED answer ("valid, but not now; retrying later should work", the
    MAVLink spec's meaning) is retried every second for ``retry_s`` of the vehicle's time:
    PX4 answers so while a pre-flight check is still failing after boot (seen on stock
    SITL: arming refused 1-2 s after the estimator reported a position). Any other refusal
    (ArduPilot's pre-arm failures are FAILED) raises at once.
    """
    cmd = mavlink2.MAV_CMD_COMPONENT_ARM_DISARM
    give_up = registry.clock.now() + retry_s
    while True:
        try:
            await send_command(registry, vehicle, cmd, (1.0,), policy=policy)
            break
        except CommandRejected as exc:
            if exc.result != MAV_RESULT_TEMPORARILY_REJECTED or registry.clock.now() >= give_up:
                raise
        await registry.clock.sleep(1.0, min_wall_s=MIN_WALL_TIMEOUT_S)
    deadline = registry.clock.now() + 3.0
    while not vehicle.armed:
        if registry.clock.now() > deadline:
            raise CommandTimeout(vehicle.sysid, cmd, 1, what="heartbeat confirming ARMED")
        await registry.wait_change(0.5)


async def disarm(
    registry: Registry, vehicle: Vehicle, *, policy: CommandPolicy | None = None
) -> None:
    """MAV_CMD_COMPONENT_ARM_DISARM(0) (never forced), acknowledged, then confirmed."""
    cmd = mavlink2.MAV_CMD_COMPONENT_ARM_DISARM
    await send_command(registry, vehicle, cmd, (0.0,), policy=policy)
    deadline = registry.clock.now() + 3.0
    while vehicle.armed:
        if registry.clock.now() > deadline:
            raise CommandTimeout(vehicle.sysid, cmd, 1, what="heartbeat confirming DISARMED")
        await registry.wait_change(0.5)


def send_position_target(
    vehicle: Vehicle, lat_deg: float, lon_deg: float, alt_amsl_m: float, time_boot_ms: int = 0
) -> None:
    """One SET_POSITION_TARGET_GLOBAL_INT (position only, altitude AMSL): what PX4 takes in
    OFFBOARD and ArduPilot Copter in GUIDED. A stream of them (PX4 wants > 2 Hz) is the
    caller's job; nothing is acknowledged."""
    vehicle.send(
        vehicle.link.mav.set_position_target_global_int_encode(
            time_boot_ms & 0xFFFFFFFF,
            vehicle.sysid,
            vehicle.compid,
            MAV_FRAME_GLOBAL_INT,
            POSITION_ONLY_TYPE_MASK,
            round(lat_deg * 1e7),
            round(lon_deg * 1e7),
            float(alt_amsl_m),
            0.0,
            0.0,
            0.0,
            0.0,
            0.0,
            0.0,
            0.0,
            0.0,
        )
    )


def _param_bytes(name: str) -> bytes:
    return name.encode("ascii")


async def _param_exchange(
    registry: Registry, vehicle: Vehicle, name: str, request: MavMessage, pol: CommandPolicy
) -> float:
    loop = asyncio.get_running_loop()
    key = (vehicle.sysid, name)
    for _ in range(pol.attempts):
        fut: asyncio.Future[ParamValue] = loop.create_future()
        registry.param_waiters.setdefault(key, []).append(fut)
        vehicle.send(request)
        try:
            async with registry.clock.timeout(pol.timeout_s, min_wall_s=MIN_WALL_TIMEOUT_S):
                msg = await fut
        except TimeoutError:
            continue
        value = float(msg.param_value)
        if not math.isfinite(value):
            raise ParamError(vehicle.sysid, name, f"vehicle reported a non-finite value {value}")
        return value
    registry.param_waiters.pop(key, None)
    raise ParamError(vehicle.sysid, name, f"no PARAM_VALUE after {pol.attempts} attempts")


async def read_param(
    registry: Registry, vehicle: Vehicle, name: str, *, policy: CommandPolicy | None = None
) -> float:
    """PARAM_REQUEST_READ by name; the PARAM_VALUE's value."""
    req = vehicle.link.mav.param_request_read_encode(
        vehicle.sysid, vehicle.compid, _param_bytes(name), -1
    )
    return await _param_exchange(registry, vehicle, name, req, policy or CommandPolicy())


async def set_param(
    registry: Registry,
    vehicle: Vehicle,
    name: str,
    value: float,
    *,
    param_type: int = MAV_PARAM_TYPE_REAL32,
    policy: CommandPolicy | None = None,
) -> float:
    """PARAM_SET, and the value the vehicle echoes back (verify it yourself)."""
    req = vehicle.link.mav.param_set_encode(
        vehicle.sysid, vehicle.compid, _param_bytes(name), float(value), param_type
    )
    return await _param_exchange(registry, vehicle, name, req, policy or CommandPolicy())
