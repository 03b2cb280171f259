"""The control tick: what goes on the wire for a policy's actions, policy swap, fallback,
and the fixed-rate schedule on a scaled clock; real UDP to a pymavlink peer."""

from __future__ import annotations

import asyncio
import math
import socket
from typing import Any

import numpy as np
import pytest
import torch
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from swarmcore.clock import ScaledClock
from swarmcore.frames import enu_to_geodetic, euler_ned_from_q, thrust_dir_yaw_from_q_ned
from swarmcore.scenario import load_scenario
from swarmcore.world import TeamState
from swarmctl.controller import ATTITUDE_TYPE_MASK, Controller
from swarmctl.controller_attitude import SCALAR_BELOW, attitude_targets, q_ned_from_thrust_heading
from swarmctl.link import MavLink
from swarmctl.registry import Registry
from swarmctl.safety import SafetyConfig, SafetyLayer
from swarmctl.telemetry import TelemetryStore

torch.set_num_threads(1)
SC = load_scenario("3v1-fan")


class Fixed:
    def __init__(self, action: list[float], name: str = "fixed") -> None:
        self.action = torch.tensor(action)
        self.name = name
        self.seen: list[TeamState] = []

    def act(self, state: TeamState) -> torch.Tensor:
        self.seen.append(state)
        return self.action.expand(1, state.p_pos.shape[1], 3).clone()


class Broken:
    name = "broken"

    def act(self, state: TeamState) -> torch.Tensor:
        raise RuntimeError("weights on fire")


def _frame(enc: Any, msg: Any) -> bytes:
    buf = bytes(msg.pack(enc))
    enc.seq = (enc.seq + 1) % 256
    return buf


async def _rig(policy: Any, clock: ScaledClock) -> tuple[Any, ...]:
    ids = [1, 2, 3]
    tel = TelemetryStore(SC.origin, ids, [101])
    reg = Registry(ids, [101], clock=clock, telemetry=tel)
    link = MavLink("udpin:127.0.0.1:0", reg.handle)
    await link.__aenter__()
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    sock.setblocking(False)
    for sysid in [*ids, 101]:
        enc = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=1)
        sock.sendto(_frame(enc, enc.heartbeat_encode(2, 12, 129, 6 << 16, 4)), link.local_address)
        lat, lon, alt = enu_to_geodetic(10.0 * sysid, 0.0, 100.0, SC.origin)
        sock.sendto(
            _frame(
                enc,
                enc.global_position_int_encode(
                    0, round(lat * 1e7), round(lon * 1e7), round(alt * 1e3), 0, 0, 0, 0, 0
                ),
            ),
            link.local_address,
        )
    async with asyncio.timeout(3):
        while tel.stats.positions < 4:
            await asyncio.sleep(0.01)
    ctl = Controller(SC, policy, registry=reg, telemetry=tel, clock=clock)
    # The encoding is under test here, not the safety layer (10 m apart would trip the
    # separation): tests/test_safety_*.py cover that.
    ctl.safety = SafetyLayer(SC, ctl.bounds, SafetyConfig(enabled=False))
    return ctl, link, sock, tel


async def _recv_setpoints(sock: socket.socket, n: int) -> list[Any]:
    loop = asyncio.get_running_loop()
    parser = mavlink2.MAVLink(None)
    out: list[Any] = []
    async with asyncio.timeout(3):
        while len(out) < n:
            data = await loop.sock_recv(sock, 4096)
            out += [
                m for m in parser.parse_buffer(data) or [] if m.get_type() == "SET_ATTITUDE_TARGET"
            ]
    return out


async def test_tick_encodes_attitude_and_thrust_per_streaming_pursuer() -> None:
    theta, psi, n = 1.1, -2.0, 1.6
    pol = Fixed([theta, psi, n])
    ctl, link, sock, tel = await _rig(pol, ScaledClock(1.0))
    headings = [0.3, -1.2, 2.0]
    try:
        tel.rpy_enu_rad[0][:, 2] = headings  # as ATTITUDE reported them
        ctl.set_hover_thrust(2, 0.4)
        ctl.start_streaming(1, 2)  # 3 is not streamed
        ctl.include(1)
        ctl.include(2)
        ctl.engage()
        ctl.tick()
        sps = await _recv_setpoints(sock, 2)
        assert sorted(m.target_system for m in sps) == [1, 2]
        by_id = {m.target_system: m for m in sps}
        for m in sps:
            assert m.type_mask == ATTITUDE_TYPE_MASK
            d, yaw = thrust_dir_yaw_from_q_ned(torch.tensor(m.q))
            want = [
                math.cos(theta) * math.cos(psi),
                math.cos(theta) * math.sin(psi),
                math.sin(theta),
            ]
            assert d.tolist() == pytest.approx(want, abs=1e-5)
            # The heading is the one the vehicle had when its stream started, not a_psi.
            assert float(yaw) == pytest.approx(headings[m.target_system - 1], abs=1e-5)
        assert by_id[1].thrust == pytest.approx(n * SC.pursuer.hover_thrust)
        assert by_id[2].thrust == pytest.approx(n * 0.4)
        st = pol.seen[0]
        assert st.p_active.tolist() == [[True, True, False]]
        assert st.p_pos[0, :, 0].tolist() == pytest.approx([10.0, 20.0, 30.0], abs=0.05)
        assert ctl.stats.ticks == 1 and ctl.stats.setpoints_sent == 2
    finally:
        sock.close()
        await link.__aexit__(None, None, None)


async def test_the_heading_is_held_while_the_thrust_turns_and_boost_is_undone() -> None:
    """The thrust azimuth reverses tick to tick; the setpoint's heading stays the one
    held since the stream started, whatever the vehicle's yaw does meanwhile; a stream
    that stops and starts again holds the heading of its new start. With ArduPilot's
    angle boost on, the thrust is sent times cos(tilt), so the boosted thrust is a_n *
    hover along body z."""
    pol = Fixed([1.0, 0.5, 1.2])
    ctl, link, sock, tel = await _rig(pol, ScaledClock(1.0))
    try:
        tel.rpy_enu_rad[0][:, 2] = 0.7
        ctl.start_streaming(1)
        ctl.include(1)
        ctl.set_angle_boost(1, True)
        ctl.engage()
        for k, psi in enumerate((0.5, 0.5 - math.pi, -2.5)):  # a reversal, then a turn
            pol.action = torch.tensor([1.0, psi, 1.2])
            tel.rpy_enu_rad[0][0, 2] = 0.7 + 0.2 * k  # the vehicle's yaw wanders
            ctl.tick()
            (m,) = await _recv_setpoints(sock, 1)
            d, yaw = thrust_dir_yaw_from_q_ned(torch.tensor(m.q))
            assert float(yaw) == pytest.approx(0.7, abs=1e-5)
            assert math.atan2(float(d[1]), float(d[0])) == pytest.approx(
                math.atan2(math.sin(psi), math.cos(psi)), abs=1e-5
            )
            assert float(d[2]) == pytest.approx(math.sin(1.0), abs=1e-5)
            assert m.thrust == pytest.approx(1.2 * SC.pursuer.hover_thrust * math.sin(1.0))
        assert ctl.held_heading_deg(1) == pytest.approx(math.degrees(0.7))
        ctl.stop_streaming(1)
        assert ctl.held_heading_deg(1) is None
        tel.rpy_enu_rad[0][0, 2] = -0.4
        ctl.start_streaming(1)
        ctl.tick()
        (m,) = await _recv_setpoints(sock, 1)
        assert float(thrust_dir_yaw_from_q_ned(torch.tensor(m.q))[1]) == pytest.approx(-0.4)
        # The old mapping, for comparison only: yaw = the thrust azimuth.
        ctl.heading_mode = "thrust"
        ctl.tick()
        (m,) = await _recv_setpoints(sock, 1)
        assert float(thrust_dir_yaw_from_q_ned(torch.tensor(m.q))[1]) == pytest.approx(-2.5)
    finally:
        sock.close()
        await link.__aexit__(None, None, None)


async def test_out_of_bounds_actions_hand_the_tick_to_the_fallback() -> None:
    ctl, link, sock, _ = await _rig(Fixed([0.0, 0.5, 9.0]), ScaledClock(1.0))
    events: list[tuple[str, str]] = []
    ctl.on_event = lambda kind, text: events.append((kind, text))
    try:
        ctl.start_streaming(1)
        for s in (1, 2, 3):
            ctl.include(s)
        ctl.engage()
        ctl.tick()
        (m,) = await _recv_setpoints(sock, 1)
        d, _ = thrust_dir_yaw_from_q_ned(torch.tensor(m.q))
        tilt = math.degrees(math.acos(float(d[2])))
        assert tilt <= SC.pursuer.tilt_max_deg + 1e-3
        assert 0.0 <= m.thrust <= 1.0
        assert ctl.stats.policy_out_of_bounds == 1 and ctl.stats.policy_errors == 1
        assert [k for k, _ in events] == ["fallback"] and "out-of-bound" in events[0][1]
    finally:
        sock.close()
        await link.__aexit__(None, None, None)


async def test_the_vehicles_tilt_limit_clips_the_commanded_tilt() -> None:
    """The policy asks for the scenario's full tilt; pursuer 1 reported 25 degrees."""
    theta = math.pi / 2 - math.radians(SC.pursuer.tilt_max_deg)
    ctl, link, sock, _ = await _rig(Fixed([theta, 0.3, 1.0]), ScaledClock(1.0))
    try:
        ctl.set_tilt_limit(1, 25.0)
        assert ctl.tilt_limit_deg(1) == pytest.approx(25.0)
        assert ctl.tilt_limit_deg(2) == pytest.approx(SC.pursuer.tilt_max_deg)
        ctl.start_streaming(1, 2)
        for s in (1, 2, 3):
            ctl.include(s)
        ctl.engage()
        ctl.tick()
        by_id = {m.target_system: m for m in await _recv_setpoints(sock, 2)}
        for sysid, want in ((1, 25.0), (2, SC.pursuer.tilt_max_deg)):
            d, _ = thrust_dir_yaw_from_q_ned(torch.tensor(by_id[sysid].q))
            assert math.degrees(math.acos(float(d[2]))) == pytest.approx(want, abs=0.05)
        # Vertical thrust first: the clipped pursuer's thrust times the cosine of its tilt
        # is the unclipped one's (the same vertical thrust); only the horizontal is lost.
        vertical = {
            s: by_id[s].thrust * math.cos(math.radians(t))
            for s, t in ((1, 25.0), (2, SC.pursuer.tilt_max_deg))
        }
        assert by_id[1].thrust < by_id[2].thrust
        assert vertical[1] == pytest.approx(vertical[2], rel=1e-5)
    finally:
        sock.close()
        await link.__aexit__(None, None, None)


class Told(Fixed):
    """A policy with a drag fit of its own (as the rule-based pursuer's ``drag``) that
    keeps what the controller says flew."""

    def __init__(self, action: list[float]) -> None:
        super().__init__(action, "told")
        self.flew: list[torch.Tensor] = []
        self.drag = self

    def commanded(self, action: torch.Tensor) -> None:
        self.flew.append(action.clone())


async def test_the_policy_is_told_the_actions_flown() -> None:
    """What the tilt clip (and the safety layer) made of its actions, not what it asked."""
    theta = math.pi / 2 - math.radians(SC.pursuer.tilt_max_deg)
    pol = Told([theta, 0.3, 1.5])
    ctl, link, sock, _ = await _rig(pol, ScaledClock(1.0))
    try:
        ctl.set_tilt_limit(1, 25.0)
        ctl.start_streaming(1, 2, 3)
        for s in (1, 2, 3):
            ctl.include(s)
        ctl.engage()
        ctl.tick()
        assert len(pol.flew) == 1 and tuple(pol.flew[0].shape) == (1, 3, 3)
        flew = pol.flew[0][0]
        assert math.degrees(math.pi / 2 - float(flew[0, 0])) == pytest.approx(25.0, abs=1e-6)
        assert float(flew[0, 2]) < 1.5  # the same vertical thrust at the smaller tilt
        assert torch.allclose(flew[1:], pol.action.to(flew.dtype).expand(2, 3))
    finally:
        sock.close()
        await link.__aexit__(None, None, None)


async def test_swap_at_tick_boundary_and_fallback_on_failure() -> None:
    first, second = Fixed([1.5, 0.0, 1.0], "first"), Fixed([1.5, 0.0, 1.0], "second")
    ctl, link, sock, _ = await _rig(first, ScaledClock(1.0))
    try:
        for s in (1, 2, 3):
            ctl.include(s)
        ctl.engage()
        ctl.tick()
        ctl.swap_policy(second)
        assert ctl.policy is first  # not before the next tick
        ctl.tick()
        assert ctl.policy is second and len(first.seen) == 1 and len(second.seen) == 1
        ctl.swap_policy(Broken())
        ctl.tick()
        assert ctl.stats.policy_errors == 1  # the rule-based pursuer flew that tick
    finally:
        sock.close()
        await link.__aexit__(None, None, None)


async def test_fixed_rate_loop_on_a_scaled_clock() -> None:
    clock = ScaledClock(20.0)
    ctl, link, sock, _ = await _rig(Fixed([1.5, 0.0, 1.0]), clock)
    try:
        task = asyncio.create_task(ctl.run())
        await clock.sleep(3.0)  # 3 simulated seconds at 10 Hz
        ctl.stop()
        await task
        # Absolute deadlines: ticks + misses account for every period (no drift).
        assert 28 <= ctl.stats.ticks + ctl.stats.deadline_misses <= 32
        summary = ctl.stats.summary()
        assert summary["rate_hz"] == pytest.approx(10.0) and summary["latency_ms_p50"] > 0
    finally:
        sock.close()
        await link.__aexit__(None, None, None)


def test_setpoint_quaternions_tilt_about_the_held_heading() -> None:
    """Over random thrust directions up to 60 deg of tilt and random headings: body z
    along the thrust, and the ZYX Euler yaw an autopilot reads is the heading itself."""
    rng = np.random.default_rng(7)
    n = 500
    elev = rng.uniform(math.radians(30), math.pi / 2, n)
    az = rng.uniform(-math.pi, math.pi, n)
    heading = rng.uniform(-math.pi, math.pi, n)
    want = np.stack((np.cos(elev) * np.cos(az), np.cos(elev) * np.sin(az), np.sin(elev)), -1)
    q = q_ned_from_thrust_heading(want, heading)
    assert np.allclose((q * q).sum(-1), 1.0)
    d, yaw = thrust_dir_yaw_from_q_ned(torch.from_numpy(q))
    assert np.allclose(d.numpy(), want, atol=1e-9)
    err = np.angle(np.exp(1j * (yaw.numpy() - heading)))
    assert np.abs(err).max() < 1e-9
    rpy = euler_ned_from_q(torch.from_numpy(q)).numpy()  # as ATTITUDE would report it
    err_ned = np.angle(np.exp(1j * (rpy[:, 2] - (math.pi / 2 - heading))))
    assert np.abs(err_ned).max() < 1e-9


def test_small_fleets_setpoints_in_python_floats_are_numpys() -> None:
    """Under ``SCALAR_BELOW`` actions the quaternions come from Python floats (the tick's
    budget), above from numpy: the same formula, so the same setpoints either way."""
    rng = np.random.default_rng(3)
    for n in (1, 2, 5, SCALAR_BELOW - 1):
        act = np.column_stack(
            (rng.uniform(0.0, math.pi / 2, n), rng.uniform(-4, 4, n), rng.uniform(0, 2.5, n))
        )
        hover, heading = rng.uniform(0.2, 0.7, n), rng.uniform(-4, 4, n)
        boost = rng.random(n) < 0.5
        q, thrust = attitude_targets(act, hover, heading, boost)
        c, s = np.cos(act[:, 0]), np.sin(act[:, 0])
        thrust_dir = np.stack((c * np.cos(act[:, 1]), c * np.sin(act[:, 1]), s), -1)
        np.testing.assert_allclose(q, q_ned_from_thrust_heading(thrust_dir, heading), atol=1e-12)
        assert q.shape == (n, 4) and (q[:, 0] >= 0).all()
        want = np.clip(act[:, 2] * hover * np.where(boost, s, 1.0), 0.0, 1.0)
        np.testing.assert_array_equal(thrust, want)
    big = np.tile(act, (4, 1))  # SCALAR_BELOW or more: numpy's path, the same rows
    q_big, _ = attitude_targets(big, np.tile(hover, 4), np.tile(heading, 4), np.tile(boost, 4))
    np.testing.assert_allclose(q_big[: len(act)], q, atol=1e-12)
