"""MAVLink 2 signing in the mock SITL, proven with a spoofer on the port.

A SET_ATTITUDE_TARGET injected by someone without the key steers a pursuer when
signing is off (so these tests can fail) and is dropped, counted by kind, when it is
on; a client holding the key (pymavlink's ``mavutil`` with ``setup_signing``) is obeyed.
"""

from __future__ import annotations

import asyncio
import socket
import struct
from collections.abc import AsyncIterator

import pytest
from sitl_helpers import PX4_OFFBOARD, SIM_SETPOINT_PERIOD_S, Gcs, stream_attitude

from sitl_mock.mavlink import MockSitl, SitlConfigError
from sitl_mock.mavlink.dialect import mavlink
from swarmcore import load_scenario
from swarmcore.clock import VirtualClock
from swarmcore.signing import Signer, SigningConfig, Verdict, Verifier

KEY = bytes(range(7, 39))
WRONG_KEY = bytes(range(50, 82))
SPEEDUP = 5.0


def _setpoint(sysid_from: int = 250, mavlink1: bool = False) -> bytes:
    msg = mavlink.MAVLink_set_attitude_target_message(
        0, 1, 1, 0b0000_0111, [0.966, 0.259, 0.0, 0.0], 0, 0, 0, 0.7
    )
    return bytes(msg.pack(mavlink.MAVLink(None, sysid_from, 190), force_mavlink1=mavlink1))


async def _settle() -> None:
    await asyncio.sleep(0.15)


@pytest.fixture
async def raw() -> AsyncIterator[socket.socket]:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    yield s
    s.close()


async def _mock(key: bytes | None) -> MockSitl:
    return MockSitl(load_scenario("3v1-triangle"), speedup=SPEEDUP, gcs=None, signing_key=key)


async def test_without_signing_the_spoofer_steers_the_pursuer(raw: socket.socket) -> None:
    async with await _mock(None) as sitl:
        addr = ("127.0.0.1", sitl.gcs_local_port)
        raw.sendto(_setpoint(), addr)
        wrong = Signer(SigningConfig(WRONG_KEY)).sign_frame(_setpoint())
        raw.sendto(wrong, addr)  # a signature nobody checks
        await _settle()
        assert sitl.vehicle(1).counters.setpoints == 2
        assert sitl.vehicle(1).setpoint_thrust == pytest.approx(0.7)
        assert sitl.counters()["signing"] is None


@pytest.mark.parametrize("kind", ["unsigned", "wrong_key", "mavlink1", "replayed"])
async def test_with_signing_the_spoofer_is_dropped_and_counted(
    raw: socket.socket, kind: str
) -> None:
    async with await _mock(KEY) as sitl:
        addr = ("127.0.0.1", sitl.gcs_local_port)
        expected_setpoints = 0
        if kind == "unsigned":
            frame = _setpoint()
        elif kind == "wrong_key":
            frame = Signer(SigningConfig(WRONG_KEY)).sign_frame(_setpoint())
        elif kind == "mavlink1":
            frame = _setpoint(mavlink1=True)
        else:  # a genuine frame, recorded and played back
            frame = Signer(SigningConfig(KEY, 2)).sign_frame(_setpoint())
            raw.sendto(frame, addr)
            await _settle()
            expected_setpoints = 1
        for _ in range(3):
            raw.sendto(frame, addr)
        await _settle()
        v = sitl.vehicle(1)
        assert v.counters.setpoints == expected_setpoints
        c = sitl.counters()
        counter = {"wrong_key": "bad_signature", "replayed": "replayed"}.get(kind, "unsigned")
        assert c[counter] == 3
        assert c["signing"][kind if kind != "wrong_key" else "bad_signature"] == 3
        assert c["datagrams_ignored"] == 3
        assert c["handler_errors"] == 0 and c["dispatch_errors"] == 0


async def test_a_forged_future_timestamp_does_not_lock_out_the_genuine_client(
    raw: socket.socket,
) -> None:
    genuine = Signer(SigningConfig(KEY, 4))
    async with await _mock(KEY) as sitl:
        addr = ("127.0.0.1", sitl.gcs_local_port)
        raw.sendto(genuine.sign_frame(_setpoint()), addr)
        forged = bytearray(genuine.sign_frame(_setpoint()))
        ts = int.from_bytes(forged[-12:-6], "little") + 10**9
        forged[-12:-6] = struct.pack("<Q", ts)[:6]
        forged[-6:] = b"\x55" * 6
        raw.sendto(bytes(forged), addr)
        await _settle()
        for _ in range(3):
            raw.sendto(genuine.sign_frame(_setpoint()), addr)
        await _settle()
        assert sitl.vehicle(1).counters.setpoints == 4
        assert sitl.counters()["signing"]["bad_signature"] == 1


async def test_a_signed_client_is_obeyed_and_everything_it_hears_is_signed() -> None:
    """On a paced lockstep clock with the setpoints timed on it: a wall-time stream against
    a scaled clock went stale under load, and PX4 refused OFFBOARD (1, CI at load 6)."""
    gcs = Gcs()
    gcs.conn.setup_signing(KEY, sign_outgoing=True, link_id=1)
    clock = VirtualClock(max_speedup=SPEEDUP)
    try:
        async with MockSitl(
            load_scenario("3v1-triangle"),
            clock=clock,
            gcs=("127.0.0.1", gcs.port),
            signing_key=KEY,
        ) as sitl:
            clock.start()
            try:
                await gcs.wait_heartbeat(1)
                assert gcs.conn.mav.signing.goodsig_count > 0
                q = [0.966, 0.0, 0.259, 0.0]
                stream = asyncio.create_task(
                    stream_attitude(gcs, 1, q, 0.6, SIM_SETPOINT_PERIOD_S, clock=sitl.clock)
                )
                try:
                    await clock.sleep(0.3)
                    custom = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
                    set_mode = mavlink.MAV_CMD_DO_SET_MODE
                    result = await gcs.command_retrying(1, set_mode, custom, 6, 0)
                    assert result == mavlink.MAV_RESULT_ACCEPTED
                    hb = await gcs.recv_until(
                        lambda m: (
                            m.get_type() == "HEARTBEAT"
                            and m.get_srcSystem() == 1
                            and m.custom_mode == PX4_OFFBOARD
                        )
                    )
                    assert hb.get_signed()  # type: ignore[attr-defined]
                finally:
                    stream.cancel()
            finally:
                await clock.stop()
            assert sitl.vehicle(1).counters.setpoints > 0
            c = sitl.counters()
            assert c["signing"]["accepted"] > 0
            assert c["unsigned"] == c["bad_signature"] == c["replayed"] == 0
            # Our own verifier agrees with pymavlink's on what the mock sends.
            assert gcs.conn.mav.signing.badsig_count == 0
    finally:
        gcs.close()


async def test_mock_telemetry_verifies_with_the_shared_verifier(raw: socket.socket) -> None:
    raw.bind(("127.0.0.1", 0))
    raw.setblocking(False)
    port = raw.getsockname()[1]
    verifier = Verifier(SigningConfig(KEY))
    loop = asyncio.get_running_loop()
    async with MockSitl(
        load_scenario("3v1-triangle"), speedup=SPEEDUP, gcs=("127.0.0.1", port), signing_key=KEY
    ):
        verdicts = []
        async with asyncio.timeout(5.0):
            while len(verdicts) < 20:
                data = await loop.sock_recv(raw, 4096)
                for m in mavlink.MAVLink(None).parse_buffer(data) or []:
                    verdicts.append(verifier.check(m.get_msgbuf()))
    assert set(verdicts) == {Verdict.ACCEPTED}


def test_a_bad_key_is_refused_with_the_option_named() -> None:
    with pytest.raises(SitlConfigError) as exc:
        MockSitl(load_scenario("3v1-fan"), signing_key=b"short")
    assert exc.value.option == "signing_key"
    assert "short" not in str(exc.value)  # the (bad) secret is not echoed
