"""MAVLink 2 signing on the bridge, proven with a spoofer on the bridge's port.

Fake telemetry (a heartbeat that binds pursuer 1 and a position for it) injected by
someone without the key is believed when signing is off (so these tests can fail) and
dropped, counted by kind, when it is on. The verifier is ``swarmcore.signing``'s
signature-first one: a forged frame with a future timestamp does not lock the genuine
stream out. Then a whole signed engagement against the signed mock.
"""

from __future__ import annotations

import asyncio
import socket
from collections.abc import AsyncIterator
from typing import Any

import pytest
import torch
from conftest import LOCKSTEP
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from policy.registry import resolve_policy
from swarmcore.frames import enu_to_geodetic
from swarmcore.scenario import load_scenario
from swarmcore.signing import Signer, SigningConfig, timestamp_10us
from swarmctl.bridge import Bridge
from swarmctl.embedded import fly_embedded
from swarmctl.engagement import EngagementConfig

torch.set_num_threads(1)
SC = load_scenario("3v1-triangle")
KEY = bytes(range(3, 35))
WRONG_KEY = bytes(range(90, 122))
MAV_AUTOPILOT_PX4 = 12
FAST = EngagementConfig(discover_timeout_s=3.0, position_timeout_s=3.0)


def _frames(sysid: int = 1, *, mavlink1: bool = False, east_m: float = 333.0) -> list[bytes]:
    """A pursuer's heartbeat and a position 333 m east of the origin, as a spoofer sends them."""
    enc = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=1)
    lat, lon, alt = enu_to_geodetic(east_m, 0.0, 120.0, SC.origin)
    msgs = [
        enc.heartbeat_encode(2, MAV_AUTOPILOT_PX4, 129, 6 << 16, 4),
        enc.global_position_int_encode(
            0, round(lat * 1e7), round(lon * 1e7), round(alt * 1e3), 0, 0, 0, 0, 0
        ),
    ]
    out = []
    for m in msgs:
        out.append(bytes(m.pack(enc, force_mavlink1=mavlink1)))
        enc.seq = (enc.seq + 1) % 256
    return out


@pytest.fixture
async def spoofer() -> AsyncIterator[socket.socket]:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    yield s
    s.close()


async def _bridge(key: bytes | None) -> Bridge:
    return Bridge(
        SC,
        ["udpin:127.0.0.1:0"],
        resolve_policy("heuristic", SC),
        signing=SigningConfig(key) if key is not None else None,
    )


async def _received(bridge: Bridge, n_bytes: int) -> None:
    """Until the link has taken ``n_bytes`` in (whatever it made of them)."""
    async with asyncio.timeout(5):
        while bridge.links[0].stats.bytes_received < n_bytes:
            await asyncio.sleep(0.005)


async def _send(sock: socket.socket, bridge: Bridge, frames: list[bytes]) -> None:
    addr = bridge.links[0].local_address
    assert addr is not None
    before = bridge.links[0].stats.bytes_received
    for f in frames:
        sock.sendto(f, addr)
    await _received(bridge, before + sum(len(f) for f in frames))


def _believed(bridge: Bridge) -> bool:
    """Did the spoof land: pursuer 1 bound, and its position 333 m east stored?"""
    return 1 in bridge.registry.vehicles and bridge.telemetry.pos_enu_m[0][0][0] == pytest.approx(
        333.0, abs=0.5
    )


async def test_without_signing_fake_telemetry_is_believed(spoofer: socket.socket) -> None:
    async with await _bridge(None) as bridge:
        await _send(spoofer, bridge, _frames())
        assert _believed(bridge)
        assert bridge.telemetry.stats.positions == 1


@pytest.mark.parametrize("kind", ["unsigned", "wrong_key", "mavlink1", "replayed"])
async def test_with_signing_fake_telemetry_is_dropped_and_counted(
    spoofer: socket.socket, kind: str
) -> None:
    async with await _bridge(KEY) as bridge:
        st = bridge.links[0].stats
        if kind == "unsigned":
            frames = _frames()
        elif kind == "wrong_key":
            frames = [Signer(SigningConfig(WRONG_KEY)).sign_frame(f) for f in _frames()]
        elif kind == "mavlink1":
            frames = _frames(mavlink1=True)
        else:
            # Genuine frames (someone with the key sent them at 100 m east), recorded and
            # replayed later with a spoofed position... the replay is the same bytes.
            genuine = [Signer(SigningConfig(KEY, 3)).sign_frame(f) for f in _frames(east_m=100.0)]
            await _send(spoofer, bridge, genuine)
            assert 1 in bridge.registry.vehicles and bridge.telemetry.stats.positions == 1
            frames = genuine
        await _send(spoofer, bridge, frames)
        assert not _believed(bridge)
        counted = {
            "unsigned": st.unsigned,
            "wrong_key": st.bad_signature,
            "mavlink1": st.mavlink1,
            "replayed": st.replayed,
        }
        assert counted[kind] == 2
        assert st.signing_rejected == 2
        expected_ok = 2 if kind == "replayed" else 0
        assert st.received == expected_ok
        assert bridge.telemetry.stats.positions == (1 if kind == "replayed" else 0)


async def test_forged_future_timestamp_does_not_lock_the_genuine_stream_out(
    spoofer: socket.socket,
) -> None:
    async with await _bridge(KEY) as bridge:
        genuine = Signer(SigningConfig(KEY, 5))
        await _send(spoofer, bridge, [genuine.sign_frame(f) for f in _frames(east_m=50.0)])
        assert bridge.telemetry.stats.positions == 1
        # The attacker copies the stream's link id, writes a timestamp a day ahead and
        # signs with a guess: pymavlink's own check would store that timestamp first.
        future = timestamp_10us(1e9 + 2e9) + 86_400 * 100_000
        forged = [Signer(SigningConfig(WRONG_KEY, 5)).sign_frame(f, future) for f in _frames()]
        await _send(spoofer, bridge, forged)
        assert bridge.links[0].stats.bad_signature == 2
        await _send(spoofer, bridge, [genuine.sign_frame(f) for f in _frames(east_m=60.0)])
        assert bridge.telemetry.stats.positions == 2  # still accepted
        assert bridge.telemetry.pos_enu_m[0][0][0] == pytest.approx(60.0, abs=0.5)


async def test_outgoing_frames_are_signed(spoofer: socket.socket) -> None:
    async with await _bridge(KEY) as bridge:
        genuine = Signer(SigningConfig(KEY, 1))
        await _send(spoofer, bridge, [genuine.sign_frame(f) for f in _frames()])
        v = bridge.registry.vehicles[1]
        v.send(v.link.mav.command_long_encode(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0))
        spoofer.settimeout(5)
        while True:
            data = spoofer.recv(4096)
            if data[0] == 0xFD and data[7] == 76:  # COMMAND_LONG, not the GCS heartbeat
                break
        from swarmcore.signing import Verdict, Verifier

        assert data[2] & 0x01  # the signed flag
        assert Verifier(SigningConfig(KEY)).check(data) is Verdict.ACCEPTED
        assert Verifier(SigningConfig(WRONG_KEY)).check(data) is Verdict.BAD_SIGNATURE


async def test_signed_engagement_against_the_signed_mock_captures() -> None:
    seen: dict[str, Any] = {}
    sc = SC.model_copy(update={"capture": SC.capture.model_copy(update={"radius_m": 60.0})})

    def start(bridge: Any, sitl: Any) -> None:
        seen["bridge"], seen["sitl"] = bridge, sitl

    result = await fly_embedded(
        sc,
        resolve_policy("heuristic", sc),
        seed=2,
        speedup=LOCKSTEP,
        config=FAST,
        signing_key=KEY,
        on_start=start,
    )
    assert result.outcome == "captured", result.reason
    link = next(iter(result.links.values()))
    assert link["received"] > 100 and link["unsigned"] == link["bad_signature"] == 0
    mock = seen["sitl"].counters()["signing"]
    assert mock["accepted"] > 100 and mock["accepted"] == sum(mock.values())


async def test_mismatched_keys_never_discover_a_vehicle() -> None:
    from sitl_mock.mavlink import MockSitl
    from swarmcore.clock import ScaledClock
    from swarmctl.engagement import run_engagement

    clock = ScaledClock(10.0)
    bridge = Bridge(
        SC,
        ["udpin:127.0.0.1:0"],
        resolve_policy("heuristic", SC),
        clock=clock,
        signing=SigningConfig(KEY),
    )
    async with bridge:
        port = bridge.links[0].local_address[1]  # type: ignore[index]
        async with MockSitl(
            SC, clock=clock, gcs=("127.0.0.1", port), signing_key=WRONG_KEY
        ) as sitl:
            result = await run_engagement(bridge, FAST)
            mock = sitl.counters()["signing"]
    assert result.outcome == "aborted" and "heartbeat" in result.reason
    assert bridge.links[0].stats.bad_signature > 0 and bridge.links[0].stats.received == 0
    assert bridge.registry.vehicles == {}
    assert mock["accepted"] == 0 and mock["bad_signature"] > 0
