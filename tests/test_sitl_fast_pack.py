"""The mock's encoder (``sitl_mock.mavlink.dialect.Encoder``) frames unsigned messages
without arrays or strings itself: byte for byte what ``msg.pack`` gives, for every such
type of the dialect (random values, payloads cut at their trailing zeros, the sequence
wrap, interleaved with types pymavlink still packs); signed encoders keep pymavlink's
path, and the frames parse back with pymavlink."""

from __future__ import annotations

import random
import struct
from typing import Any

import pytest

from sitl_mock.mavlink.dialect import _PACKINGS, Encoder, mavlink, new_parser
from swarmcore.signing import Signer, SigningConfig

KEY = bytes(range(5, 37))


def _random_message(rng: random.Random, cls: Any) -> Any:
    """A message of ``cls`` decoded from random payload bytes (zero tails often)."""
    size = cls.unpacker.size
    raw = bytearray(rng.randbytes(size))
    if rng.random() < 0.4:
        cut = rng.randrange(size + 1)
        raw[cut:] = bytes(size - cut)
    t = cls.unpacker.unpack(bytes(raw))
    fields = [t[o] for o in cls.orders]
    return cls(*fields)


def _reference(msg: Any, mav: Any) -> bytes:
    buf = bytes(msg.pack(mav))
    mav.seq = (mav.seq + 1) % 256
    return buf


def test_the_packed_types_are_the_simple_ones_and_the_streamed_telemetry() -> None:
    streamed = {
        mavlink.MAVLink_global_position_int_message,
        mavlink.MAVLink_attitude_message,
        mavlink.MAVLink_local_position_ned_message,
        mavlink.MAVLink_heartbeat_message,
        mavlink.MAVLink_sys_status_message,
        mavlink.MAVLink_extended_sys_state_message,
        mavlink.MAVLink_command_ack_message,
    }
    assert streamed <= set(_PACKINGS)
    for cls in _PACKINGS:
        assert sum(cls.lengths) == len(cls.lengths) and "s" not in cls.unpacker.format
    assert mavlink.MAVLink_statustext_message not in _PACKINGS  # a string: pymavlink's
    assert mavlink.MAVLink_home_position_message not in _PACKINGS  # an array: pymavlink's


def test_every_simple_type_is_framed_as_pymavlink_frames_it() -> None:
    rng = random.Random("pack")
    enc = Encoder(42, component_id=1)
    ref = mavlink.MAVLink(None, srcSystem=42, srcComponent=1)
    home = mavlink.MAVLink_home_position_message(1, 2, 3, 0.0, 0.0, 0.0, [1, 0, 0, 0], 0, 0, 0, 5)
    for k in range(3):
        for cls in sorted(_PACKINGS, key=lambda c: c.id):
            msg = _random_message(rng, cls)
            assert enc.pack(msg) == _reference(msg, ref), cls.msgname
            if k == 1:  # a type pymavlink packs, between them: one sequence for both
                assert enc.pack(home) == _reference(home, ref)
    assert enc.mav.seq == ref.seq


def test_all_zero_payloads_keep_one_byte_and_the_frames_parse_back() -> None:
    enc = Encoder(7)
    ref = mavlink.MAVLink(None, srcSystem=7, srcComponent=1)
    for cls in (mavlink.MAVLink_attitude_message, mavlink.MAVLink_global_position_int_message):
        zero = cls(*([0] * len(cls.fieldnames)))
        buf = enc.pack(zero)
        assert buf == _reference(zero, ref) and buf[1] == 1
        (back,) = new_parser().parse_buffer(buf)
        assert back.get_type() == cls.msgname and back.get_srcSystem() == 7


@pytest.mark.parametrize("fast", [True, False])
def test_signed_encoders_keep_pymavlink_signing(fast: bool) -> None:
    msg = mavlink.MAVLink_attitude_message(10, 0.1, 0.2, 0.3, 0.0, 0.0, 0.0)
    a, b = Encoder(3), Encoder(3)
    a.fast = fast
    b.fast = False
    clock = lambda: 1_800_000_000.0  # noqa: E731
    a.signer = Signer(SigningConfig(KEY, 1), wall_clock=clock)
    b.signer = Signer(SigningConfig(KEY, 1), wall_clock=clock)
    for _ in range(3):
        sa, sb = a.pack(msg), b.pack(msg)
        assert sa == sb and sa[2] & mavlink.MAVLINK_IFLAG_SIGNED
    # pymavlink's own signing state on the encoder (no Signer): its path too
    c, d = Encoder(3), mavlink.MAVLink(None, srcSystem=3, srcComponent=1)
    for mav in (c.mav, d):
        mav.signing.secret_key, mav.signing.sign_outgoing, mav.signing.timestamp = KEY, True, 9
    assert c.pack(msg) == _reference(msg, d)


def test_the_sequence_wraps_as_pymavlink_s_does() -> None:
    enc = Encoder(9)
    ref = mavlink.MAVLink(None, srcSystem=9, srcComponent=1)
    msg = mavlink.MAVLink_heartbeat_message(2, 12, 0, 0, 4, 3)
    seqs = []
    for _ in range(300):
        buf = enc.pack(msg)
        assert buf == _reference(msg, ref)
        seqs.append(struct.unpack_from("B", buf, 4)[0])
    assert seqs[255] == 255 and seqs[256] == 0
