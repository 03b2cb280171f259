"""The fast SET_ATTITUDE_TARGET encoder (``swarmctl.fast_encode``): byte for byte what
pymavlink packs (random values, trailing-zero truncation, the sequence wrap, signed by
the link's Signer and by pymavlink's own signing state, interleaved with other messages on
the same encoder), the controller's tick with it and without it, and a real pymavlink
receiver on loopback UDP that parses the frames and checks their signatures."""

from __future__ import annotations

import asyncio
import random
import socket
import struct
from typing import Any

import numpy as np
import pytest
import torch
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from swarmcore.clock import VirtualClock
from swarmcore.scenario import load_scenario
from swarmcore.signing import Signer, SigningConfig, Verdict, Verifier
from swarmcore.world import TeamState
from swarmctl.autopilots import Px4
from swarmctl.controller import ATTITUDE_TYPE_MASK, Controller
from swarmctl.fast_encode import BATCH_MIN, AttitudeTargetEncoder
from swarmctl.link import MavLink
from swarmctl.registry import Registry, Vehicle
from swarmctl.safety import SafetyConfig, SafetyLayer
from swarmctl.telemetry import TelemetryStore

KEY = bytes(range(7, 39))
T0_UNIX_S = 1_800_000_000.0


def _float(rng: random.Random) -> float:
    kind = rng.randrange(6)
    if kind == 0:
        return 0.0
    if kind == 1:
        return -0.0
    if kind == 2:
        return rng.uniform(-1.0, 1.0)
    if kind == 3:
        return rng.uniform(-1e30, 1e30)
    if kind == 4:
        return rng.choice((1e-40, -3e-42, 1.0, -1.0, 0.1))  # subnormal, exact, inexact
    return struct.unpack("<f", rng.randbytes(4))[0] if rng.random() < 0.5 else 0.5


def _args(rng: random.Random) -> tuple[Any, ...]:
    """SET_ATTITUDE_TARGET's arguments, often zero at the end (the payload is cut there)."""
    zero_tail = rng.random() < 0.3
    q = [_float(rng) for _ in range(4)]
    rates = [_float(rng) for _ in range(3)]
    thrust = _float(rng)
    ts, tc, mask = rng.randrange(256), rng.randrange(256), rng.randrange(256)
    if zero_tail:
        ts, tc, mask, thrust = rng.choice((0, ts)), 0, 0, 0.0
        if rng.random() < 0.3:  # everything zero: one payload byte stays
            q, rates, ts = [0.0] * 4, [0.0] * 3, 0
    boot_ms = rng.choice((0, rng.randrange(1 << 32)))
    return (boot_ms, ts, tc, mask, q, *rates, thrust)


def _pymavlink_frame(mav: Any, signer: Signer | None, args: tuple[Any, ...]) -> bytes:
    """What ``MavLink.encode`` sends for these arguments (pymavlink's message object)."""
    msg = mav.set_attitude_target_encode(*args)
    buf = signer.pack(msg, mav) if signer is not None else bytes(msg.pack(mav))
    mav.seq = (mav.seq + 1) % 256
    return buf


def _other_frame(mav: Any, signer: Signer | None, i: int) -> bytes:
    msg = mav.heartbeat_encode(6, 8, 0, i & 0xFF, 4)
    buf = signer.pack(msg, mav) if signer is not None else bytes(msg.pack(mav))
    mav.seq = (mav.seq + 1) % 256
    return buf


def _pair(seq: int) -> tuple[Any, Any]:
    ref = mavlink2.MAVLink(None, srcSystem=255, srcComponent=190)
    fast = mavlink2.MAVLink(None, srcSystem=255, srcComponent=190)
    ref.seq = fast.seq = seq
    return ref, fast


@pytest.mark.parametrize("signed", [False, True])
def test_frames_are_pymavlinks_bytes_across_the_sequence_wrap(signed: bool) -> None:
    rng = random.Random(11 if signed else 12)
    ref, fast = _pair(seq=200)
    wall = [T0_UNIX_S]
    sig_ref = Signer(SigningConfig(KEY, 5), wall_clock=lambda: wall[0]) if signed else None
    sig_fast = Signer(SigningConfig(KEY, 5), wall_clock=lambda: wall[0]) if signed else None
    enc = AttitudeTargetEncoder(fast, sig_fast)
    seqs, stamps, cut = [], [], 0
    for i in range(1500):
        args = _args(rng)
        want = _pymavlink_frame(ref, sig_ref, args)
        got = enc.encode(*args)
        assert got == want, f"frame {i}: args {args}"
        seqs.append(got[4])
        cut += got[1] < mavlink2.MAVLink_set_attitude_target_message.unpacker.size
        if signed:
            assert got[2] == mavlink2.MAVLINK_IFLAG_SIGNED
            stamps.append(int.from_bytes(got[-12:-6], "little"))
        if i % 7 == 0:  # another message on the same encoder and signer
            assert _other_frame(fast, sig_fast, i) == _other_frame(ref, sig_ref, i)
        wall[0] += rng.choice((0.0, 1e-6, 0.01, -0.5))  # the wall clock may step back
    assert fast.seq == ref.seq
    assert 255 in seqs and 0 in seqs  # it wrapped
    assert cut > 100  # the truncation was exercised
    assert stamps == sorted(stamps) and len(set(stamps)) == len(stamps)


def test_frames_signed_by_pymavlinks_own_signing_state() -> None:
    rng = random.Random(13)
    ref, fast = _pair(seq=250)
    for mav in (ref, fast):
        mav.signing.secret_key = KEY
        mav.signing.link_id = 9
        mav.signing.sign_outgoing = True
        mav.signing.timestamp = 123_456_789
    enc = AttitudeTargetEncoder(fast)
    for i in range(300):
        args = _args(rng)
        assert enc.encode(*args) == _pymavlink_frame(ref, None, args), f"frame {i}"
        if i % 5 == 0:
            assert _other_frame(fast, None, i) == _other_frame(ref, None, i)
    assert fast.signing.timestamp == ref.signing.timestamp == 123_456_789 + 300 + 60
    assert fast.seq == ref.seq


@pytest.mark.parametrize("signing", ["off", "signer", "pymavlink"])
@pytest.mark.parametrize("type_mask", [ATTITUDE_TYPE_MASK, 0, 255])
def test_a_batch_is_the_frames_one_by_one(signing: str, type_mask: int) -> None:
    rng = np.random.default_rng(15)
    ref, fast = _pair(seq=240)
    sig_ref = sig_fast = None
    if signing == "signer":
        sig_ref = Signer(SigningConfig(KEY, 4), wall_clock=lambda: T0_UNIX_S)
        sig_fast = Signer(SigningConfig(KEY, 4), wall_clock=lambda: T0_UNIX_S)
    elif signing == "pymavlink":
        for mav in (ref, fast):
            mav.signing.secret_key, mav.signing.link_id = KEY, 6
            mav.signing.sign_outgoing, mav.signing.timestamp = True, 42
    enc = AttitudeTargetEncoder(fast, sig_fast)
    assert BATCH_MIN <= 40  # both the record array and the frame-by-frame path are run
    for size in (0, 1, 7, 40, 200):
        sysids = rng.integers(0, 256, size)
        compids = rng.integers(0, 256, size)
        sysids[::4] = compids[::2] = 0  # with type_mask 0, payloads cut short
        q = rng.uniform(-1, 1, (size, 4))
        q[::5] = 0.0  # zero floats inside the payload
        thrust = rng.uniform(0, 1, size)
        thrust[::3] = 0.0
        boot_ms = int(rng.integers(0, 1 << 32))
        got = enc.encode_many(boot_ms, sysids, compids, type_mask, q, thrust)
        want = [
            _pymavlink_frame(
                ref, sig_ref, (boot_ms, int(s), int(c), type_mask, qi, 0.0, 0.0, 0.0, float(t))
            )
            for s, c, qi, t in zip(sysids, compids, q.tolist(), thrust, strict=True)
        ]
        assert got == want, f"batch of {size}"
        assert _other_frame(fast, sig_fast, size) == _other_frame(ref, sig_ref, size)
    assert fast.seq == ref.seq == (240 + 248 + 5) % 256


def test_a_frame_differs_when_a_field_does() -> None:
    # The comparison above is not vacuous: each argument changes the bytes.
    args = (1000, 3, 1, ATTITUDE_TYPE_MASK, [0.9, 0.1, 0.2, 0.3], 0.0, 0.0, 0.0, 0.6)
    base = AttitudeTargetEncoder(_pair(7)[0]).encode(*args)
    for k in range(len(args)):
        other = list(args)
        other[k] = [0.9, 0.1, 0.2, 0.4] if k == 4 else args[k] + 1  # type: ignore[operator]
        assert AttitudeTargetEncoder(_pair(7)[0]).encode(*other) != base
    assert AttitudeTargetEncoder(_pair(8)[0]).encode(*args) != base


async def _recv(sock: socket.socket, n: int) -> list[bytes]:
    loop = asyncio.get_running_loop()
    out: list[bytes] = []
    async with asyncio.timeout(3):
        while len(out) < n:
            out.append(await loop.sock_recv(sock, 4096))
    return out


async def test_a_pymavlink_receiver_parses_and_verifies_the_frames() -> None:
    sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sink.bind(("127.0.0.1", 0))
    sink.setblocking(False)
    addr = sink.getsockname()
    rng = random.Random(14)
    sent: list[tuple[Any, ...]] = []
    try:
        async with MavLink(f"udpout:{addr[0]}:{addr[1]}", signing=SigningConfig(KEY, 2)) as link:
            link.mav.seq = 250
            for i in range(20):
                args = (i, 1 + i % 3, 1, ATTITUDE_TYPE_MASK, [rng.uniform(-1, 1) for _ in "wxyz"])
                args += (0.0, 0.0, 0.0, rng.uniform(0, 1))
                sent.append(args)
                link.send_frames([(link.attitude_target.encode(*args), addr)])
                if i % 4 == 0:
                    link.send(link.mav.heartbeat_encode(6, 8, 0, 0, 4))
            datagrams = await _recv(sink, 25)
            assert link.stats.sent == 25
    finally:
        sink.close()
    rx = mavlink2.MAVLink(None)
    rx.signing.secret_key = KEY  # pymavlink then refuses any frame whose signature fails
    verifier = Verifier(SigningConfig(KEY, 0))
    msgs = []
    for d in datagrams:
        assert verifier.check(d) is Verdict.ACCEPTED
        msgs += rx.parse_buffer(d) or []
    assert rx.signing.goodsig_count == 25 and rx.signing.badsig_count == 0
    assert [m.get_seq() for m in msgs] == [(250 + i) % 256 for i in range(25)]
    sps = [m for m in msgs if m.get_type() == "SET_ATTITUDE_TARGET"]
    assert len(sps) == 20
    for m, args in zip(sps, sent, strict=True):
        assert m.get_srcSystem() == 255 and m.get_srcComponent() == 190
        assert (m.time_boot_ms, m.target_system, m.target_component, m.type_mask) == args[:4]
        assert m.q == pytest.approx(args[4], abs=1e-7)
        assert m.thrust == pytest.approx(args[8], abs=1e-7)
    # The same receiver refuses a frame whose signature byte is altered.
    bad = bytearray(datagrams[0])
    bad[-1] ^= 0x01
    assert verifier.check(bytes(bad)) is Verdict.BAD_SIGNATURE
    fresh = mavlink2.MAVLink(None)
    fresh.signing.secret_key = KEY
    with pytest.raises(mavlink2.MAVError, match="signature"):
        fresh.parse_buffer(bytes(bad))


class _Fixed:
    name = "fixed"

    def act(self, state: TeamState) -> torch.Tensor:
        n = state.p_pos.shape[1]
        a = torch.tensor([[1.2, 0.4, 1.1]]).expand(n, 3) + torch.linspace(0, 0.2, n)[:, None]
        return a.unsqueeze(0).clone()


async def test_the_controllers_tick_sends_the_same_bytes_fast_or_not() -> None:
    sc = load_scenario("5v2")
    ids = [1, 2, 3, 4, 5]
    clock = VirtualClock()  # never started: time stays 0, both ticks see the same now
    tel = TelemetryStore(sc.origin, ids, [101, 102])
    reg = Registry(ids, [101, 102], clock=clock, telemetry=tel)
    sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sink.bind(("127.0.0.1", 0))
    sink.setblocking(False)
    port = sink.getsockname()[1]
    try:
        async with MavLink("udpin:127.0.0.1:0") as link:
            for i, s in enumerate(ids):
                reg.vehicles[s] = Vehicle(s, 1, "pursuer", link, ("127.0.0.1", port), Px4(), 12)
                tel.pos_enu_m[0][i] = (30.0 * i, 10.0, 100.0)
                tel.rpy_enu_rad[0][i, 2] = 0.3 * i
            tel.t_pos_s[0][:] = tel.t_pos_s[1][:] = 0.0
            ctl = Controller(sc, _Fixed(), registry=reg, telemetry=tel, clock=clock)
            ctl.safety = SafetyLayer(sc, ctl.bounds, SafetyConfig(enabled=False))
            ctl.start_streaming(*ids[:4])  # 5 is not streamed
            for s in ids:
                ctl.include(s)
            ctl.engage()
            ticks = {}
            for fast in (True, False, True):
                link.mav.seq = 254
                ctl.fast_encode = fast
                ctl.tick()
                ticks[fast] = await _recv(sink, 4)
            assert link.stats.sent == 12 and ctl.stats.setpoints_sent == 12
    finally:
        sink.close()
    assert ticks[True] == ticks[False]
    msgs = [mavlink2.MAVLink(None).parse_buffer(d)[0] for d in ticks[True]]
    assert [m.target_system for m in msgs] == [1, 2, 3, 4]
    assert [m.get_seq() for m in msgs] == [254, 255, 0, 1]
    assert len({tuple(np.round(m.q, 6)) for m in msgs}) == 4  # four different setpoints
