"""Registry binding, commands with ACKs, retries and typed errors, parameters and
telemetry conversion, against small pymavlink peers over real loopback UDP."""

from __future__ import annotations

import asyncio
import math
from typing import Any

import numpy as np
import pytest
import torch
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from swarmcore.clock import ScaledClock
from swarmcore.frames import (
    attitude_ned_from_thrust_dir_np,
    enu_to_geodetic,
    euler_ned_from_q,
    q_ned_from_thrust_dir,
    q_ned_from_thrust_dir_np,
)
from swarmcore.kinematics import attitude_rpy, thrust_direction
from swarmcore.scenario import load_scenario
from swarmctl.autopilots import ArduPilotCopter, Px4
from swarmctl.errors import CommandRejected, CommandTimeout, ParamError
from swarmctl.link import MavLink
from swarmctl.protocol import CommandPolicy, read_param, send_command, set_mode
from swarmctl.registry import Registry, parse_id_list
from swarmctl.telemetry import TelemetryStore, rpy_enu_from_ned

SC = load_scenario("5v2")
FAST = CommandPolicy(timeout_s=0.3, attempts=2)


class Peer(asyncio.DatagramProtocol):
    """A scripted vehicle: heartbeats on demand; answers commands per ``ack`` and params."""

    def __init__(self, sysid: int, autopilot: int = 12) -> None:
        self.enc = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=1)
        self.parser = mavlink2.MAVLink(None)
        self.autopilot = autopilot
        self.custom_mode = 4 << 16 | 3 << 24
        self.ack: int | None = 0  # MAV_RESULT to answer; None: stay silent
        self.params = {"MPC_THR_HOVER": 0.42}
        self.commands: list[Any] = []
        self.transport: Any = None
        self.gcs: Any = None

    def connection_made(self, transport: Any) -> None:
        self.transport = transport

    def send(self, msg: Any) -> None:
        buf = bytes(msg.pack(self.enc))
        self.enc.seq = (self.enc.seq + 1) % 256
        self.transport.sendto(buf, self.gcs)

    def heartbeat(self) -> None:
        self.send(self.enc.heartbeat_encode(2, self.autopilot, 129, self.custom_mode, 4))

    def datagram_received(self, data: bytes, addr: Any) -> None:
        for m in self.parser.parse_buffer(data) or []:
            if m.get_type() == "COMMAND_LONG":
                self.commands.append(m)
                if self.ack is None:
                    continue
                if m.command == mavlink2.MAV_CMD_DO_SET_MODE and self.ack == 0:
                    self.custom_mode = int(m.param2) << 16 | int(m.param3) << 24
                self.send(self.enc.command_ack_encode(m.command, self.ack))
                self.heartbeat()
            elif m.get_type() == "PARAM_REQUEST_READ":
                name = m.param_id.rstrip("\x00")
                if name in self.params:
                    self.send(
                        self.enc.param_value_encode(name.encode(), self.params[name], 9, 1, 0)
                    )


async def _setup(gcs: MavLink, *peers: Peer) -> list[Any]:
    loop = asyncio.get_running_loop()
    transports = []
    for p in peers:
        p.gcs = gcs.local_address
        t, _ = await loop.create_datagram_endpoint(lambda p=p: p, local_addr=("127.0.0.1", 0))
        transports.append(t)
        p.heartbeat()
    return transports


def _stack(pursuers: list[int], targets: list[int]) -> tuple[Registry, TelemetryStore]:
    tel = TelemetryStore(SC.origin, pursuers, targets)
    return Registry(pursuers, targets, clock=ScaledClock(1.0), telemetry=tel), tel


async def _until(pred: Any, timeout_s: float = 3.0) -> None:
    async with asyncio.timeout(timeout_s):
        while not pred():
            await asyncio.sleep(0.01)


def test_id_lists() -> None:
    assert parse_id_list("2, 3,4", "--pursuers") == [2, 3, 4]
    for bad in ("", "0", "255", "a", "2,2"):
        with pytest.raises(ValueError, match="--pursuers"):
            parse_id_list(bad, "--pursuers")


async def test_binding_wrong_address_unknown_ids_and_profiles() -> None:
    reg, _ = _stack([1, 2], [101])
    async with MavLink("udpin:127.0.0.1:0", reg.handle) as link:
        px4, apm, twin, stranger = Peer(1), Peer(2, autopilot=3), Peer(1), Peer(42)
        ts = await _setup(link, px4, apm)
        await _until(lambda: len(reg.vehicles) == 2)
        ts += await _setup(link, twin, stranger)
        await _until(lambda: reg.stats.wrong_address >= 1 and reg.stats.unknown_sysid >= 1)
        assert isinstance(reg.vehicles[1].autopilot, Px4)
        assert isinstance(reg.vehicles[2].autopilot, ArduPilotCopter)
        assert reg.vehicles[1].mode_name == "AUTO.LOITER"
        assert reg.vehicles[1].addr == ("127.0.0.1", ts[0].get_extra_info("sockname")[1])
        assert link.stats.dropped == 1
        assert reg.stats.unknown_sysid_set == {42}
        assert reg.missing() == [101]
        for t in ts:
            t.close()


async def test_mode_change_ack_nack_and_silence() -> None:
    reg, _ = _stack([1], [])
    async with MavLink("udpin:127.0.0.1:0", reg.handle) as link:
        peer = Peer(1)
        (t,) = await _setup(link, peer)
        await _until(lambda: 1 in reg.vehicles)
        v = reg.vehicles[1]
        await set_mode(reg, v, Px4().offboard_mode(), policy=FAST)
        assert Px4().is_offboard(v.custom_mode)
        assert await read_param(reg, v, "MPC_THR_HOVER", policy=FAST) == pytest.approx(0.42)
        with pytest.raises(ParamError, match="NO_SUCH"):
            await read_param(reg, v, "NO_SUCH", policy=FAST)
        peer.ack = 4  # MAV_RESULT_FAILED
        with pytest.raises(CommandRejected) as rej:
            await set_mode(reg, v, Px4().hold_mode(), policy=FAST)
        assert rej.value.sysid == 1 and rej.value.result_name == "MAV_RESULT_FAILED"
        peer.ack = None
        n = len(peer.commands)
        with pytest.raises(CommandTimeout) as to:
            await send_command(reg, v, 400, (1.0,), policy=FAST)
        assert to.value.attempts == 2 and len(peer.commands) - n == 2
        # Retransmissions count up in COMMAND_LONG.confirmation.
        assert [c.confirmation for c in peer.commands[-2:]] == [0, 1]
        t.close()


async def test_telemetry_converted_once_into_enu_and_absurd_values_rejected() -> None:
    reg, tel = _stack([1], [101])
    async with MavLink("udpin:127.0.0.1:0", reg.handle) as link:
        peer, target = Peer(1), Peer(101, autopilot=8)
        ts = await _setup(link, peer, target)
        await _until(lambda: len(reg.vehicles) == 2)
        lat, lon, alt = enu_to_geodetic(120.0, -340.0, 95.0, SC.origin)
        # NED velocity (north 3, east 4, down -1) m/s in cm/s.
        peer.send(
            peer.enc.global_position_int_encode(
                0, round(lat * 1e7), round(lon * 1e7), round(alt * 1e3), 95000, 300, 400, 100, 0
            )
        )
        theta, psi = torch.tensor(1.2), torch.tensor(0.7)
        q = q_ned_from_thrust_dir(thrust_direction(theta, psi), psi)
        roll, pitch, yaw = euler_ned_from_q(q).tolist()
        peer.send(peer.enc.attitude_encode(0, roll, pitch, yaw, 0, 0, 0))
        peer.send(peer.enc.attitude_encode(0, math.nan, 0, 0, 0, 0, 0))
        peer.send(peer.enc.global_position_int_encode(0, 0, 0, 0, 0, 0, 0, 0, 0))
        peer.send(
            peer.enc.global_position_int_encode(
                0, round(lat * 1e7), round(lon * 1e7), round(alt * 1e3), 0, 30000, 0, 0, 0
            )
        )
        await _until(lambda: tel.stats.rejected == 3 and tel.stats.attitudes == 1)
        assert tel.pos_enu_m[0][0] == pytest.approx([120.0, -340.0, 95.0], abs=0.05)
        assert tel.vel_enu_m_s[0][0] == pytest.approx([4.0, 3.0, -1.0])
        expected = attitude_rpy(thrust_direction(theta, psi), psi).tolist()
        assert tel.rpy_enu_rad[0][0] == pytest.approx(expected, abs=1e-5)
        state = tel.team_state([True], [True], 0.0)
        assert state.p_pos.shape == (1, 1, 3) and state.e_pos.shape == (1, 1, 3)
        assert tel.fresh(0, reg.clock.now()).all() and not tel.fresh(1, reg.clock.now()).any()
        for t in ts:
            t.close()


def test_rpy_conversion_matches_the_frames_module() -> None:
    gen = torch.Generator().manual_seed(0)
    for _ in range(20):
        theta = torch.rand((), generator=gen) * 0.8 + 0.7
        psi = (torch.rand((), generator=gen) * 2 - 1) * math.pi
        q = q_ned_from_thrust_dir(thrust_direction(theta, psi), psi)
        got = rpy_enu_from_ned(*euler_ned_from_q(q).tolist())
        want = attitude_rpy(thrust_direction(theta, psi), psi).tolist()
        assert got == pytest.approx(want, abs=1e-5)


def test_mode_tables() -> None:
    px4, apm = Px4(), ArduPilotCopter()
    off, hold = px4.offboard_mode(), px4.hold_mode()
    assert off.custom_mode == 6 << 16 and (off.param2, off.param3) == (6.0, 0.0)
    assert hold.custom_mode == (4 << 16) | (3 << 24) and (hold.param2, hold.param3) == (4.0, 3.0)
    assert px4.mode_name(hold.custom_mode) == "AUTO.LOITER" and px4.is_offboard(off.custom_mode)
    assert not px4.is_offboard(hold.custom_mode) and px4.hover_param == "MPC_THR_HOVER"
    assert apm.offboard_mode().custom_mode == 4 and apm.hold_mode().custom_mode == 5
    assert apm.is_offboard(20) and apm.is_hold(17) and apm.mode_name(20) == "GUIDED_NOGPS"
    assert apm.hover_param == "MOT_THST_HOVER"


def test_the_mocks_attitude_from_one_matrix_matches_the_quaternion_path() -> None:
    """``attitude_ned_from_thrust_dir_np`` (the mock's ATTITUDE and ATTITUDE_QUATERNION of
    a step, from one rotation matrix) gives the quaternion of ``q_ned_from_thrust_dir`` and
    the Euler angles ``euler_ned_from_q`` reads from it: level, tilted up to 80 degrees,
    every heading."""
    gen = torch.Generator().manual_seed(1)
    theta = 0.2 + 1.4 * torch.rand(64, generator=gen)
    psi = (torch.rand(64, generator=gen) * 2 - 1) * math.pi
    dirs, yaws = thrust_direction(theta, psi).double(), psi.double()
    dirs[:4] = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)  # level
    q, rpy = attitude_ned_from_thrust_dir_np(dirs.numpy(), yaws.numpy())
    assert q.shape == (64, 4) and rpy.shape == (64, 3) and q.dtype == rpy.dtype == np.float64
    np.testing.assert_array_equal(q, q_ned_from_thrust_dir_np(dirs.numpy(), yaws.numpy()))
    want = euler_ned_from_q(torch.from_numpy(q)).numpy()
    np.testing.assert_allclose(rpy, want, atol=1e-6)  # the directions are float32 unit vectors
    assert rpy[:4, :2] == pytest.approx(np.zeros((4, 2)), abs=1e-12)  # level: no roll, pitch
