"""Bad input never crashes the mock: every kind is counted, dropped, and the fleet flies on."""

from __future__ import annotations

import asyncio
import random
import socket
from collections.abc import AsyncIterator

import pytest
from sitl_helpers import Gcs, lockstep_fleet

from sitl_mock.mavlink import MockSitl, SitlConfigError
from sitl_mock.mavlink.dialect import mavlink
from swarmcore import load_scenario

SPEEDUP = 5.0


@pytest.fixture
async def fleet() -> AsyncIterator[tuple[MockSitl, Gcs, socket.socket]]:
    """A fleet on the paced lockstep clock (a slow host slows simulated time down instead
    of starving the mock) and a raw socket to send garbage from."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as raw:
        async with lockstep_fleet("3v1-triangle", max_speedup=SPEEDUP) as (sitl, gcs):
            yield sitl, gcs, raw


def _packet(msg: mavlink.MAVLink_message, sysid: int = 200) -> bytes:
    return bytes(msg.pack(mavlink.MAVLink(None, srcSystem=sysid, srcComponent=190)))


def _valid_command() -> bytes:
    return _packet(mavlink.MAVLink_command_long_message(1, 1, 31010, 0, 0, 0, 0, 0, 0, 0, 0))


async def _settle(sitl: MockSitl, datagrams: int) -> None:
    """Wait until the mock has taken in ``datagrams`` in all (its ``datagrams_rx``): a
    condition, not a sleep, so a slow host only waits longer."""
    async with asyncio.timeout(30):
        while sitl.counters()["datagrams_rx"] < datagrams:
            await asyncio.sleep(0.005)


async def test_each_kind_of_bad_datagram_is_counted(
    fleet: tuple[MockSitl, Gcs, socket.socket],
) -> None:
    sitl, gcs, raw = fleet
    addr = ("127.0.0.1", sitl.gcs_local_port)
    good = _valid_command()
    n = sitl.counters()["datagrams_rx"]

    raw.sendto(b"\x00\x01hello, not mavlink\xff" * 5, addr)
    await _settle(sitl, n := n + 1)
    assert sitl.counters()["garbage"] >= 1

    bad_crc = bytearray(good)
    bad_crc[-1] ^= 0xFF
    raw.sendto(bytes(bad_crc), addr)
    await _settle(sitl, n := n + 1)
    assert sitl.counters()["bad_crc"] == 1

    # A well-framed MAVLink 2 packet with an id no dialect knows (0xABCDE).
    unknown = bytearray(good)
    unknown[7:10] = bytes((0xDE, 0xBC, 0x0A))
    raw.sendto(bytes(unknown), addr)
    await _settle(sitl, n := n + 1)
    assert sitl.counters()["unknown_msgid"] == 1

    raw.sendto(good[: len(good) // 2], addr)  # truncated
    await _settle(sitl, n := n + 1)
    assert sitl.counters()["truncated"] == 1

    flags = bytearray(good)
    flags[2] = 0x80  # an incompat flag nobody defines
    raw.sendto(bytes(flags), addr)
    await _settle(sitl, n := n + 1)

    raw.sendto(b"", addr)
    raw.sendto(bytes(range(256)) * 4, addr)
    await _settle(sitl, n := n + 2)

    # Targeted at a system that does not exist: dropped, not answered.
    raw.sendto(
        _packet(mavlink.MAVLink_command_long_message(77, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)), addr
    )
    # A message no vehicle emulates: counted per type.
    raw.sendto(_packet(mavlink.MAVLink_vision_position_estimate_message(0, 1, 2, 3, 0, 0, 0)), addr)
    # Our own system id coming back (a loop in a router): never acted upon.
    raw.sendto(
        _packet(
            mavlink.MAVLink_command_long_message(1, 1, 400, 0, 0, 21196, 0, 0, 0, 0, 0), sysid=1
        ),
        addr,
    )
    await _settle(sitl, n := n + 3)
    c = sitl.counters()
    assert c["not_for_us"] == 1
    assert c["unhandled"].get("VISION_POSITION_ESTIMATE") == sitl.scenario.n_pursuers
    assert c["echo_dropped"] == 1
    assert c["handler_errors"] == 0 and c["dispatch_errors"] == 0 and c["step_errors"] == 0
    assert sitl.vehicle(1).armed  # the looped-back force-disarm was ignored

    # The same datagram, intact, is still answered, and telemetry still flows.
    raw.setblocking(False)
    loop = asyncio.get_running_loop()
    raw.sendto(good, addr)
    async with asyncio.timeout(30.0):  # a condition: a slow host only waits longer
        while True:  # the raw socket is now a peer: telemetry arrives too
            reply, _ = await loop.sock_recvfrom(raw, 2048)
            acks = [
                m
                for m in mavlink.MAVLink(None).parse_buffer(reply) or []
                if m.get_type() == "COMMAND_ACK"
            ]
            if acks:
                assert acks[0].result == mavlink.MAV_RESULT_UNSUPPORTED
                break
    await gcs.wait_heartbeat(2)


async def test_bad_setpoints_are_dropped(fleet: tuple[MockSitl, Gcs, socket.socket]) -> None:
    sitl, gcs, _ = fleet
    n = sitl.counters()["datagrams_rx"]
    nan = float("nan")
    gcs.mav.set_attitude_target_send(0, 1, 1, 7, [nan, 0, 0, 0], 0, 0, 0, 0.5)
    gcs.mav.set_attitude_target_send(0, 1, 1, 7, [0.0, 0, 0, 0], 0, 0, 0, 0.5)  # not a rotation
    gcs.mav.set_attitude_target_send(0, 1, 1, 7, [1.0, 0, 0, 0], 0, 0, 0, float("inf"))
    await _settle(sitl, n + 3)
    assert sitl.vehicle(1).counters.setpoints_invalid == 3
    assert sitl.vehicle(1).setpoint_t_s is None
    # No valid stream, so OFFBOARD is still refused.
    custom = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    result = await gcs.command(1, mavlink.MAV_CMD_DO_SET_MODE, custom, 6, 0)
    assert result == mavlink.MAV_RESULT_TEMPORARILY_REJECTED


async def test_random_datagrams_never_hurt(fleet: tuple[MockSitl, Gcs, socket.socket]) -> None:
    sitl, gcs, raw = fleet
    addr = ("127.0.0.1", sitl.gcs_local_port)
    rng = random.Random(1234)
    good = _valid_command()
    before = sitl.counters()["datagrams_rx"]
    sent = 0
    for _ in range(300):
        kind = rng.randrange(3)
        if kind == 0:  # pure noise
            d = rng.randbytes(rng.randrange(0, 300))
        elif kind == 1:  # starts like MAVLink 2, then noise
            d = b"\xfd" + rng.randbytes(rng.randrange(0, 300))
        else:  # a valid packet with a few bytes flipped
            b = bytearray(good)
            for _ in range(rng.randrange(1, 4)):
                b[rng.randrange(len(b))] ^= 1 << rng.randrange(8)
            d = bytes(b)
        raw.sendto(d, addr)
        sent += 1
        if sent % 50 == 0:
            await asyncio.sleep(0.01)
    async with asyncio.timeout(30):  # a condition, not a sleep: a slow host only waits
        while sitl.counters()["datagrams_rx"] - before < sent:
            await asyncio.sleep(0.01)
    c = sitl.counters()
    assert c["datagrams_rx"] - before == sent
    assert c["handler_errors"] == 0 and c["dispatch_errors"] == 0 and c["step_errors"] == 0
    assert sitl.vehicle(1).armed
    await gcs.wait_heartbeat(3)
    assert await gcs.command(2, 31010) == mavlink.MAV_RESULT_UNSUPPORTED


def test_invalid_options_are_refused_with_the_option_named() -> None:
    sc = load_scenario("3v1-fan")
    with pytest.raises(SitlConfigError) as exc:
        MockSitl(sc, speedup=0.0)
    assert exc.value.option == "speedup"
    with pytest.raises(SitlConfigError) as exc:
        MockSitl(sc, autopilot="inav")  # type: ignore[arg-type]
    assert exc.value.option == "autopilot"
    with pytest.raises(SitlConfigError) as exc:
        MockSitl(sc, api_base_port=65534)
    assert exc.value.option == "api_base_port"
    with pytest.raises(SitlConfigError) as exc:
        MockSitl(sc, pursuer_rates_hz={"NOT_A_MESSAGE": 5.0})
    assert exc.value.option == "pursuer_rates_hz"
    with pytest.raises(SitlConfigError):
        MockSitl(sc, pursuer_rates_hz={"ATTITUDE": float("nan")})


async def test_a_port_in_use_is_a_clear_error() -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as taken:
        taken.bind(("127.0.0.1", 0))
        port = taken.getsockname()[1]
        mock = MockSitl(load_scenario("3v1-fan"), gcs=None, gcs_bind_port=port)
        with pytest.raises(SitlConfigError) as exc:
            async with mock:
                pass
    assert exc.value.option == "bind"
    assert str(port) in str(exc.value)


async def test_several_packets_in_one_datagram_are_all_handled(
    fleet: tuple[MockSitl, Gcs, socket.socket],
) -> None:
    sitl, _, raw = fleet
    enc = mavlink.MAVLink(None, srcSystem=201, srcComponent=190)
    bufs = []
    for sysid in (1, 2, 3):
        msg = mavlink.MAVLink_command_long_message(sysid, 1, 31010, 0, 0, 0, 0, 0, 0, 0, 0)
        bufs.append(bytes(msg.pack(enc)))
        enc.seq += 1
    raw.setblocking(False)
    raw.sendto(b"".join(bufs), ("127.0.0.1", sitl.gcs_local_port))
    loop = asyncio.get_running_loop()
    acked: set[int] = set()
    async with asyncio.timeout(30.0):
        while acked != {1, 2, 3}:
            data, _ = await loop.sock_recvfrom(raw, 2048)
            for m in mavlink.MAVLink(None).parse_buffer(data) or []:
                if m.get_type() == "COMMAND_ACK" and m.command == 31010:
                    acked.add(m.get_srcSystem())
