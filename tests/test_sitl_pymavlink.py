"""The mock SITL seen by pymavlink's mavutil: systems, telemetry, commands, parameters."""

from __future__ import annotations

import asyncio
import itertools
import math
import statistics
import struct

import pytest
from conftest import FLEET_SPEEDUP, open_fleet
from sitl_helpers import PX4_LOITER, Gcs, sim_sleep

from sitl_mock.mavlink import MockSitl
from sitl_mock.mavlink.dialect import mavlink
from swarmcore.clock import VirtualClock
from swarmcore.frames import geodetic_to_enu

pytestmark = pytest.mark.fleet(scenario="5v2", seed=3)


async def test_every_system_heartbeats_like_px4_or_a_target(fleet: tuple[MockSitl, Gcs]) -> None:
    sitl, gcs = fleet
    assert sitl.pursuer_ids == [1, 2, 3, 4, 5]
    assert sitl.evader_ids == [101, 102]
    beats: dict[int, object] = {}
    positions: dict[int, object] = {}
    for msg in await gcs.collect(1.0):
        if msg.get_type() == "HEARTBEAT":
            beats[msg.get_srcSystem()] = msg
        elif msg.get_type() == "GLOBAL_POSITION_INT":
            positions[msg.get_srcSystem()] = msg
    assert set(beats) == {1, 2, 3, 4, 5, 101, 102}
    assert set(positions) == set(beats)
    for sid in sitl.pursuer_ids:
        hb = beats[sid]
        assert hb.get_srcComponent() == 1
        assert hb.autopilot == mavlink.MAV_AUTOPILOT_PX4
        assert hb.type == mavlink.MAV_TYPE_QUADROTOR
        assert hb.base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        assert hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED  # airborne, so armed
        assert hb.custom_mode == PX4_LOITER
    for sid in sitl.evader_ids:
        assert beats[sid].autopilot == mavlink.MAV_AUTOPILOT_INVALID
    # Telemetry is the world's: every position within metres of the truth.
    truth = sitl.truth()
    origin = sitl.scenario.origin
    for k, sid in enumerate(sitl.pursuer_ids):
        m = positions[sid]
        e, n, _ = geodetic_to_enu(m.lat / 1e7, m.lon / 1e7, m.alt / 1e3, origin)
        tx, ty, tz = truth.p_pos[0, k].tolist()
        assert math.hypot(e - tx, n - ty) < 5.0
        assert abs(m.relative_alt / 1e3 - tz) < 5.0
    for k, sid in enumerate(sitl.evader_ids):
        m = positions[sid]
        e, n, _ = geodetic_to_enu(m.lat / 1e7, m.lon / 1e7, m.alt / 1e3, origin)
        tx, ty, _ = truth.e_pos[0, k].tolist()
        assert math.hypot(e - tx, n - ty) < 30.0  # evaders fly at up to 20 m/s


async def test_geodetic_and_local_positions_agree_within_centimetres(
    fleet: tuple[MockSitl, Gcs],
) -> None:
    sitl, gcs = fleet
    origin = sitl.scenario.origin
    pairs: dict[tuple[int, int], dict[str, object]] = {}
    for msg in await gcs.collect(1.0):
        if msg.get_type() in ("GLOBAL_POSITION_INT", "LOCAL_POSITION_NED"):
            pairs.setdefault((msg.get_srcSystem(), msg.time_boot_ms), {})[msg.get_type()] = msg
    checked = 0
    for both in pairs.values():
        if len(both) < 2:
            continue
        g, loc = both["GLOBAL_POSITION_INT"], both["LOCAL_POSITION_NED"]
        e, n, u = geodetic_to_enu(g.lat / 1e7, g.lon / 1e7, g.alt / 1e3, origin)
        # 1e-7 degree of latitude is 1.1 cm: the wire format's own resolution.
        assert abs(e - loc.y) < 0.02 and abs(n - loc.x) < 0.02 and abs(u + loc.z) < 0.02
        assert abs(g.vx / 100 - loc.vx) < 0.01 and abs(g.vy / 100 - loc.vy) < 0.01
        checked += 1
    assert checked >= 20


async def test_pursuers_hold_their_deployment(fleet: tuple[MockSitl, Gcs]) -> None:
    sitl, _ = fleet
    start = sitl.truth().p_pos[0].clone()
    await sim_sleep(sitl, 8.0)
    drift = (sitl.truth().p_pos[0] - start).norm(dim=-1)
    assert float(drift.max()) < 3.0


async def test_commands_are_acked_with_the_right_result(fleet: tuple[MockSitl, Gcs]) -> None:
    sitl, gcs = fleet
    nan = float("nan")
    assert await gcs.command(2, 31010) == mavlink.MAV_RESULT_UNSUPPORTED  # MAV_CMD_USER_1 + 10
    arm = mavlink.MAV_CMD_COMPONENT_ARM_DISARM
    assert await gcs.command(2, arm, 5.0) == mavlink.MAV_RESULT_DENIED
    assert await gcs.command(2, arm, nan) == mavlink.MAV_RESULT_DENIED
    assert await gcs.command(2, arm, 1.0) == mavlink.MAV_RESULT_ACCEPTED  # already armed
    assert await gcs.command(2, arm, 0.0) == mavlink.MAV_RESULT_DENIED  # in flight, not forced
    assert sitl.vehicle(2).armed
    set_mode = mavlink.MAV_CMD_DO_SET_MODE
    custom = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    assert await gcs.command(2, set_mode, custom, nan, 0) == mavlink.MAV_RESULT_DENIED
    assert await gcs.command(2, set_mode, custom, 42, 0) == mavlink.MAV_RESULT_DENIED
    # OFFBOARD without a setpoint stream: PX4 refuses the transition.
    assert await gcs.command(2, set_mode, custom, 6, 0) == mavlink.MAV_RESULT_TEMPORARILY_REJECTED
    hb = await gcs.wait_heartbeat(2)
    assert hb.custom_mode == PX4_LOITER
    assert await gcs.command(2, set_mode, custom, 4, 3) == mavlink.MAV_RESULT_ACCEPTED
    interval = mavlink.MAV_CMD_SET_MESSAGE_INTERVAL
    assert await gcs.command(2, interval, 33, -7.0) == mavlink.MAV_RESULT_DENIED
    assert await gcs.command(2, interval, 65000, 1e5) == mavlink.MAV_RESULT_DENIED
    # COMMAND_INT is answered the same way.
    gcs.mav.command_int_send(2, 1, 0, 31010, 0, 0, 0, 0, 0, 0, 0, 0, 0)
    ack = await gcs.recv_until(lambda m: m.get_type() == "COMMAND_ACK" and m.command == 31010)
    assert ack.result == mavlink.MAV_RESULT_UNSUPPORTED
    assert ack.target_system == 255
    assert sitl.counters()["commands_rejected"] >= 8


async def test_requested_messages_arrive(fleet: tuple[MockSitl, Gcs]) -> None:
    sitl, gcs = fleet
    req = mavlink.MAV_CMD_REQUEST_MESSAGE
    assert await gcs.command(3, req, mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION) == 0
    ver = await gcs.recv_until(lambda m: m.get_type() == "AUTOPILOT_VERSION")
    assert ver.get_srcSystem() == 3
    assert ver.capabilities & mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    assert ver.capabilities & mavlink.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
    assert await gcs.command(3, req, mavlink.MAVLINK_MSG_ID_HOME_POSITION) == 0
    home = await gcs.recv_until(lambda m: m.get_type() == "HOME_POSITION")
    assert home.latitude == round(sitl.scenario.origin.lat_deg * 1e7)
    assert await gcs.command(3, req, 65000) == mavlink.MAV_RESULT_DENIED
    caps = mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES
    assert await gcs.command(4, caps, 1) == mavlink.MAV_RESULT_ACCEPTED
    await gcs.recv_until(lambda m: m.get_type() == "AUTOPILOT_VERSION" and m.get_srcSystem() == 4)
    get = mavlink.MAV_CMD_GET_MESSAGE_INTERVAL
    assert await gcs.command(4, get, mavlink.MAVLINK_MSG_ID_ATTITUDE) == 0
    iv = await gcs.recv_until(lambda m: m.get_type() == "MESSAGE_INTERVAL")
    assert iv.message_id == mavlink.MAVLINK_MSG_ID_ATTITUDE and iv.interval_us == 100_000
    assert await gcs.command(4, get, 1e9) == mavlink.MAV_RESULT_DENIED
    assert sitl.counters()["handler_errors"] == 0


async def test_set_message_interval_changes_the_simulated_rate() -> None:
    """On a paced lockstep clock: the streams keep their schedule in simulated time
    however slow the host (a scaled clock drops slots after a stall), and the rates are
    measured in the messages' own time_boot_ms."""
    clock = VirtualClock(max_speedup=FLEET_SPEEDUP)
    async with open_fleet(
        "5v2", seed=3, speedup=1.0, clock=clock, wait_heartbeat=False
    ) as (sitl, gcs):
        clock.start()
        try:
            await gcs.wait_heartbeat(1)
            interval = mavlink.MAV_CMD_SET_MESSAGE_INTERVAL
            gpi = mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT
            assert await gcs.command(2, interval, gpi, 500_000) == 0  # 2 Hz
            assert await gcs.command(3, interval, gpi, -1) == 0  # off
            t0_ms = round(sitl.sim_time_s * 1000) + 300
            stamps: dict[int, list[int]] = {1: [], 2: [], 3: []}
            deadline_ms = t0_ms + 6000
            while not stamps[1] or stamps[1][-1] < deadline_ms:
                msg = await gcs.recv_until(lambda m: m.get_type() == "GLOBAL_POSITION_INT")
                sid = msg.get_srcSystem()  # type: ignore[attr-defined]
                t_ms = msg.time_boot_ms  # type: ignore[attr-defined]
                if sid in stamps and t_ms >= t0_ms:
                    stamps[sid].append(t_ms)

            def median_gap_ms(ts: list[int]) -> float:
                return statistics.median(b - a for a, b in itertools.pairwise(ts))

            assert len(stamps[1]) >= 55  # 6 s at 10 Hz, none lost
            assert median_gap_ms(stamps[1]) == pytest.approx(100, abs=10)  # the 10 Hz default
            assert len(stamps[2]) >= 10
            assert median_gap_ms(stamps[2]) == pytest.approx(500, abs=30)
            assert stamps[3] == []
            assert await gcs.command(3, interval, gpi, 0) == 0  # back to the default
            await gcs.recv_until(
                lambda m: m.get_type() == "GLOBAL_POSITION_INT" and m.get_srcSystem() == 3
            )
        finally:
            await clock.stop()


async def test_parameter_protocol(fleet: tuple[MockSitl, Gcs]) -> None:
    sitl, gcs = fleet
    gcs.mav.param_request_list_send(1, 1)
    got: dict[str, object] = {}
    count = 4  # at least; the first PARAM_VALUE says how many
    while len(got) < count:
        m = await gcs.recv_until(lambda m: m.get_type() == "PARAM_VALUE" and m.get_srcSystem() == 1)
        got[m.param_id] = m
        count = m.param_count
    hover = got["MPC_THR_HOVER"]
    assert hover.param_value == pytest.approx(sitl.scenario.pursuer.hover_thrust)
    assert hover.param_count == len(got)
    sysid = got["MAV_SYS_ID"]  # PX4 sends int32 parameters bytewise in the float field
    assert sysid.param_type == mavlink.MAV_PARAM_TYPE_INT32
    assert struct.unpack("<i", struct.pack("<f", sysid.param_value))[0] == 1

    async def set_hover(value: float) -> float:
        gcs.mav.param_set_send(1, 1, b"MPC_THR_HOVER", value, mavlink.MAV_PARAM_TYPE_REAL32)
        m = await gcs.recv_until(
            lambda m: m.get_type() == "PARAM_VALUE" and m.param_id == "MPC_THR_HOVER"
        )
        return m.param_value

    assert await set_hover(0.42) == pytest.approx(0.42)
    assert sitl.vehicle(1).hover_thrust == pytest.approx(0.42)
    assert await set_hover(float("nan")) == pytest.approx(0.42)  # refused: unchanged
    assert await set_hover(5.0) == pytest.approx(0.42)
    gcs.mav.param_request_read_send(1, 1, b"COM_OF_LOSS_T", -1)
    m = await gcs.recv_until(
        lambda m: m.get_type() == "PARAM_VALUE" and m.param_id == "COM_OF_LOSS_T"
    )
    assert m.param_value == pytest.approx(1.0)


async def test_ping_mission_list_and_ftp_are_answered(fleet: tuple[MockSitl, Gcs]) -> None:
    _, gcs = fleet
    gcs.mav.ping_send(123456, 7, 0, 0)
    pongs = set()
    while len(pongs) < 5:
        m = await gcs.recv_until(lambda m: m.get_type() == "PING" and m.seq == 7)
        assert m.target_system == 255 and m.time_usec == 123456
        pongs.add(m.get_srcSystem())
    assert pongs == {1, 2, 3, 4, 5}
    gcs.mav.mission_request_list_send(2, 1)
    m = await gcs.recv_until(lambda m: m.get_type() == "MISSION_COUNT")
    assert m.count == 0 and m.get_srcSystem() == 2
    payload = [0] * 251
    payload[0], payload[3] = 5, 4  # seq 5, OpenFileRO
    gcs.mav.file_transfer_protocol_send(0, 2, 1, payload)
    m = await gcs.recv_until(lambda m: m.get_type() == "FILE_TRANSFER_PROTOCOL")
    assert m.payload[3] == 129 and m.payload[0] == 6  # NAK, seq + 1
    gcs.mav.request_data_stream_send(2, 1, 0, 4, 1)  # MAVProxy's habit; PX4 ignores it
    await asyncio.sleep(0.1)
