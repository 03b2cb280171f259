"""Hypothesis fuzzing of the bridge's link layer: random and mutated MAVLink datagrams.

Frames of the messages the bridge consumes (and some it does not), with arbitrary field
values (NaN, infinities, absurd positions), MAVLink 1 and 2, unsigned, signed with the
key or another one, then mutated (bit flips, truncation, splices, noise). Fed through
the link's receive path into the real registry and telemetry store. Properties: nothing
raises, the handler never fails, every datagram moves the counters, bytes add up, the
telemetry store only ever holds finite values, and with signing on only frames signed
with the key reach the registry. One run over a real UDP socket too.
"""

from __future__ import annotations

import asyncio
import math
import random
import socket
from typing import Any

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from swarmcore.clock import ScaledClock
from swarmcore.scenario import load_scenario
from swarmcore.signing import Signer, SigningConfig
from swarmctl.link import MavLink
from swarmctl.registry import Registry
from swarmctl.telemetry import TelemetryStore

SC = load_scenario("3v1-triangle")
KEY = bytes(range(11, 43))
WRONG = bytes(range(60, 92))
IDS = ([1, 2, 3], [101])
SETTINGS = settings(
    max_examples=120,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
    derandomize=True,
)

floats = st.floats(allow_nan=True, allow_infinity=True, width=32)
i32 = st.integers(-(2**31), 2**31 - 1)
u8 = st.integers(0, 255)
u16 = st.integers(0, 2**16 - 1)
u32 = st.integers(0, 2**32 - 1)
i16 = st.integers(-(2**15), 2**15 - 1)


@st.composite
def messages(draw: Any) -> Any:
    kind = draw(st.sampled_from(["hb", "gpi", "att", "ack", "param", "text", "sat", "sys"]))
    if kind == "hb":
        return mavlink2.MAVLink_heartbeat_message(
            draw(u8), draw(st.sampled_from([3, 8, 12, draw(u8)])), draw(u8), draw(u32), draw(u8), 3
        )
    if kind == "gpi":
        return mavlink2.MAVLink_global_position_int_message(
            draw(u32),
            draw(i32),
            draw(i32),
            draw(i32),
            draw(i32),
            draw(i16),
            draw(i16),
            draw(i16),
            draw(u16),
        )
    if kind == "att":
        return mavlink2.MAVLink_attitude_message(
            draw(u32),
            draw(floats),
            draw(floats),
            draw(floats),
            draw(floats),
            draw(floats),
            draw(floats),
        )
    if kind == "ack":
        return mavlink2.MAVLink_command_ack_message(draw(u16), draw(u8), 0, 0, 255, 190)
    if kind == "param":
        name = draw(st.binary(min_size=0, max_size=16))
        return mavlink2.MAVLink_param_value_message(name, draw(floats), draw(u8), 10, 0)
    if kind == "text":
        return mavlink2.MAVLink_statustext_message(draw(u8), draw(st.binary(max_size=50)))
    if kind == "sat":  # what a spoofer would inject at a ground station
        return mavlink2.MAVLink_set_attitude_target_message(
            0, 1, 1, 7, [draw(floats)] * 4, 0, 0, 0, draw(floats)
        )
    return mavlink2.MAVLink_sys_status_message(*([0] * 13))


@st.composite
def datagrams(draw: Any) -> tuple[bytes, str]:
    """``(datagram, how)``: ``how`` says whether it is intact and how it is signed."""
    msg = draw(messages())
    sysid = draw(st.sampled_from([1, 2, 3, 101, 7, 255]))
    enc = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=draw(st.sampled_from([1, 1, 2])))
    v1 = draw(st.booleans()) and draw(st.booleans())
    frame = bytes(msg.pack(enc, force_mavlink1=v1))
    sign = "unsigned"
    if not v1:
        sign = draw(st.sampled_from(["unsigned", "key", "wrong"]))
        if sign != "unsigned":
            frame = Signer(SigningConfig(KEY if sign == "key" else WRONG, 1)).sign_frame(frame)
    mutation = draw(st.sampled_from(["none", "none", "flip", "cut", "splice", "noise", "tail"]))
    buf = bytearray(frame)
    if mutation == "flip":
        for _ in range(draw(st.integers(1, 4))):
            i = draw(st.integers(0, len(buf) - 1))
            buf[i] ^= 1 << draw(st.integers(0, 7))
    elif mutation == "cut":
        buf = buf[: draw(st.integers(0, len(buf) - 1))]
    elif mutation == "splice":
        buf = buf[: draw(st.integers(1, len(buf)))] + bytes(draw(st.binary(max_size=40)))
    elif mutation == "noise":
        buf = bytearray(draw(st.binary(min_size=1, max_size=300)))
    elif mutation == "tail":
        buf += bytes(draw(st.binary(min_size=1, max_size=20)))
    if not buf:
        buf = bytearray(b"\x00")
    intact = mutation == "none" or bytes(buf) == frame
    return bytes(buf), f"{'intact' if intact else 'mutated'}:{sign}:{'v1' if v1 else 'v2'}"


def _rig(signing: bool) -> tuple[MavLink, Registry, TelemetryStore]:
    tel = TelemetryStore(SC.origin, *IDS)
    reg = Registry(*IDS, clock=ScaledClock(1.0), telemetry=tel)
    link = MavLink("udpin:127.0.0.1:0", reg.handle, signing=SigningConfig(KEY) if signing else None)
    return link, reg, tel


def _total(link: MavLink) -> int:
    s = link.stats
    return s.received + s.bad_crc + s.garbage + s.unknown_ids + s.signing_rejected


def _check(link: MavLink, tel: TelemetryStore) -> None:
    assert link.stats.handler_errors == 0
    for arrays in (tel.pos_enu_m, tel.vel_enu_m_s, tel.rpy_enu_rad):
        for a in arrays:
            assert np.isfinite(a).all()


def _feed(link: MavLink, items: list[tuple[bytes, str]], signing: bool) -> None:
    addr = ("127.0.0.1", 40000)
    n_bytes = 0
    for data, how in items:
        before = _total(link)
        received = link.stats.received
        link.feed(data, addr, datagram=True)  # what the datagram endpoint calls
        n_bytes += len(data)
        assert _total(link) > before, (data, how)  # every datagram is counted somewhere
        if how.startswith("intact") and (not signing or how == "intact:key:v2"):
            assert link.stats.received == received + 1, how
        if signing and how.split(":")[1] != "key":
            assert link.stats.received == received, how  # never reaches the registry
    assert link.stats.bytes_received == n_bytes


@SETTINGS
@given(st.lists(datagrams(), min_size=1, max_size=30))
def test_random_and_mutated_frames_signing_off(items: list[tuple[bytes, str]]) -> None:
    link, _, tel = _rig(False)
    _feed(link, items, False)
    _check(link, tel)


@SETTINGS
@given(st.lists(datagrams(), min_size=1, max_size=30))
def test_random_and_mutated_frames_signing_on(items: list[tuple[bytes, str]]) -> None:
    link, _, tel = _rig(True)
    _feed(link, items, True)
    _check(link, tel)
    s = link.stats
    assert link.verifier is not None
    c = link.verifier.counters
    assert c.accepted == s.received  # the verifier passed exactly what the registry got
    assert c.rejected == s.signing_rejected


async def test_fuzzed_datagrams_over_a_real_socket() -> None:
    rng = random.Random(6)
    # Seeded mutations here: hypothesis does not drive async tests.
    items: list[tuple[bytes, str]] = []
    enc = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    frames = [
        bytes(mavlink2.MAVLink_heartbeat_message(2, 12, 129, 6 << 16, 4, 3).pack(enc)),
        bytes(mavlink2.MAVLink_attitude_message(0, math.nan, 0.1, 7.0, 0, 0, 0).pack(enc)),
    ]
    for _ in range(400):
        f = bytearray(rng.choice(frames))
        for _ in range(rng.randint(0, 3)):
            f[rng.randrange(len(f))] = rng.randrange(256)
        if rng.random() < 0.2:
            f = f[: rng.randrange(1, len(f) + 1)]
        items.append((bytes(f), "?"))
    link, reg, tel = _rig(False)
    async with link:
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 1 << 20)
        total = sum(len(d) for d, _ in items)
        for d, _ in items:
            assert link.local_address is not None
            s.sendto(d, link.local_address)
            await asyncio.sleep(0)
        async with asyncio.timeout(10):
            while link.stats.bytes_received < total:
                await asyncio.sleep(0.01)
        s.close()
    assert link.stats.bytes_received == total
    assert _total(link) >= len(items)
    _check(link, tel)
    assert 1 in reg.vehicles  # the intact heartbeats among them still bound pursuer 1
