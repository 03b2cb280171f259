"""The fast datagram decoder (``swarmctl.fast_decode``): attribute for attribute what
pymavlink's parser returns, for every message type of the dialect (random payloads, cut
trailing zeros, several frames a datagram, signed by pymavlink's own signing and by the
link's Signer); every malformed datagram (MAVLink 1, garbage, bad CRCs, unknown ids,
frames cut short, unknown incompat flags, random corruption) is refused with a
``DecodeError`` that says what and where, never another exception, never a message; and
a link with the fast path dispatches the same messages and counts the same as one
without, on a mix of good and bad datagrams, and on real loopback UDP."""

from __future__ import annotations

import asyncio
import random
import socket
import struct
from typing import Any

import pytest
from pymavlink.dialects.v10 import ardupilotmega as mavlink1
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from swarmcore.signing import Signer, SigningConfig
from swarmctl.fast_decode import DecodeError, decode_datagram
from swarmctl.link import MavLink, new_parser

KEY = bytes(range(3, 35))
TYPES = sorted(mavlink2.mavlink_map)


def _crc(body: bytes, crc_extra: int) -> int:
    return int(mavlink2.x25crc(body + bytes((crc_extra,))).crc)


def _raw_frame(
    msg_id: int,
    payload: bytes,
    *,
    seq: int = 0,
    sysid: int = 1,
    compid: int = 1,
    incompat: int = 0,
    crc_extra: int | None = None,
    signature: bytes = b"",
) -> bytes:
    """A MAVLink 2 frame built by hand (any id, flags and payload; a valid CRC)."""
    if crc_extra is None:
        crc_extra = mavlink2.mavlink_map[msg_id].crc_extra
    head = struct.pack(
        "<BBBBBBBHB", 253, len(payload), incompat, 0, seq, sysid, compid,
        msg_id & 0xFFFF, msg_id >> 16,
    )  # fmt: skip
    body = head + payload
    return body + struct.pack("<H", _crc(body[1:], crc_extra)) + signature


def _random_payload(rng: random.Random, msg_id: int) -> bytes:
    """Random bytes of the type's payload, often zero at the end (MAVLink 2 cuts it)."""
    size = mavlink2.mavlink_map[msg_id].unpacker.size
    data = bytearray(rng.randbytes(size))
    r = rng.random()
    if r < 0.3:  # a zero tail: cut on the wire, padded back by the decoder
        cut = rng.randrange(size + 1)
        data[cut:] = bytes(size - cut)
    elif r < 0.4:
        data = bytearray(size)
    end = len(data.rstrip(b"\x00")) or 1
    return bytes(data[:end])


def _pymavlink_frame(rng: random.Random, msg_id: int, mav: Any, signer: Signer | None) -> bytes:
    """A frame pymavlink packs: a message decoded from a random payload, packed again
    with ``mav``'s identity and sequence (signed by ``signer`` or ``mav``'s signing)."""
    raw = _raw_frame(msg_id, _random_payload(rng, msg_id))
    (msg,) = new_parser().parse_buffer(raw)
    assert msg.get_msgId() == msg_id, msg
    buf = signer.pack(msg, mav) if signer is not None else bytes(msg.pack(mav))
    mav.seq = (mav.seq + 1) % 256
    return buf


def _norm(value: Any) -> Any:
    """Comparable form (NaN equal to NaN, -0.0 not 0.0): repr, headers by attributes."""
    if isinstance(value, mavlink2.MAVLink_header):
        return ("header", vars(value))
    return repr(value)


def _same(fast: list[Any], ref: list[Any]) -> None:
    assert len(fast) == len(ref)
    for f, r in zip(fast, ref, strict=True):
        assert type(f) is type(r)
        assert list(vars(f)) == list(vars(r))  # the same attributes, set in the same order
        assert {k: _norm(v) for k, v in vars(f).items()} == {
            k: _norm(v) for k, v in vars(r).items()
        }
        assert f.get_msgbuf() == r.get_msgbuf()  # (pymavlink's == fails on NaN fields)


def _reference(data: bytes) -> list[Any]:
    """What the link's pymavlink parser makes of one datagram."""
    return new_parser().parse_buffer(data) or []


def _clean(msgs: list[Any]) -> bool:
    return all(
        m.get_msgId() not in (mavlink2.MAVLINK_MSG_ID_BAD_DATA, mavlink2.MAVLINK_MSG_ID_UNKNOWN)
        for m in msgs
    )


@pytest.mark.parametrize("signing", ["none", "pymavlink", "signer"])
def test_every_message_type_decodes_as_pymavlink_does(signing: str) -> None:
    rng = random.Random(f"types-{signing}")
    mav = mavlink2.MAVLink(None, srcSystem=rng.randrange(1, 255), srcComponent=1)
    signer = None
    if signing == "pymavlink":
        mav.signing.secret_key = KEY
        mav.signing.sign_outgoing = True
        mav.signing.link_id = 3
        mav.signing.timestamp = 1_000_000
    elif signing == "signer":
        signer = Signer(SigningConfig(KEY, 2), wall_clock=lambda: 1_800_000_000.0)
    for msg_id in TYPES:
        for _ in range(3):
            buf = _pymavlink_frame(rng, msg_id, mav, signer)
            ref = _reference(buf)
            assert _clean(ref) and len(ref) == 1
            _same(decode_datagram(buf), ref)


def test_hand_built_frames_of_every_type_and_the_sequence_wrap() -> None:
    """Payloads exactly as random bytes give them (NaNs, strings without NULs, any flag
    bits of enums), cut or not, every sequence number and system id."""
    rng = random.Random("raw")
    for k, msg_id in enumerate(TYPES * 2):
        buf = _raw_frame(
            msg_id, _random_payload(rng, msg_id), seq=k % 256,
            sysid=rng.randrange(256), compid=rng.randrange(256),
        )  # fmt: skip
        _same(decode_datagram(buf), _reference(buf))


def test_a_payload_longer_than_the_type_is_cut_as_pymavlink_cuts_it() -> None:
    cls = mavlink2.MAVLink_heartbeat_message
    payload = bytes(range(1, cls.unpacker.size + 5))
    buf = _raw_frame(cls.id, payload)
    ref = _reference(buf)
    assert _clean(ref)
    _same(decode_datagram(buf), ref)


def test_several_frames_in_one_datagram() -> None:
    rng = random.Random("many")
    mav = mavlink2.MAVLink(None, srcSystem=7, srcComponent=1)
    for _ in range(50):
        ids = [rng.choice(TYPES) for _ in range(rng.randrange(1, 6))]
        buf = b"".join(_pymavlink_frame(rng, i, mav, None) for i in ids)
        ref = _reference(buf)
        assert len(ref) == len(ids) and _clean(ref)
        _same(decode_datagram(buf), ref)
    assert decode_datagram(b"") == []


def _gpi_frame(**kw: Any) -> bytes:
    msg = mavlink2.MAVLink_global_position_int_message(1, 2, 3, 4, 5, 6, 7, 8, 9)
    mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    for k, v in kw.items():
        setattr(mav, k, v)
    return bytes(msg.pack(mav))


def test_malformed_datagrams_are_refused_with_what_and_where() -> None:
    good = _gpi_frame()
    hb_v1 = bytes(mavlink1.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3).pack(
        mavlink1.MAVLink(None, srcSystem=1, srcComponent=1)
    ))  # fmt: skip
    bad_crc = bytearray(good)
    bad_crc[-1] ^= 0xFF
    cases = {
        "MAVLink 1": (hb_v1, "0xfe is not the MAVLink 2 magic"),
        "garbage first": (b"\x00\x01" + good, "byte 0 of the datagram: 0x00"),
        "garbage after": (good + b"xyz", f"byte {len(good)} of the datagram: 0x78"),
        "bad CRC": (bytes(bad_crc), "bad CRC"),
        "cut short": (good[:-3], "cut short"),
        "header cut": (good[:5], "a header cut short (5 of 10 bytes)"),
        "magic alone": (b"\xfd", "a header cut short (1 of 10 bytes)"),
        "second frame cut": (good + good[:15], f"byte {len(good)} of the datagram: a frame"),
        "unknown id": (_raw_frame(60123, b"\x01\x02", crc_extra=0), "60123 is not in the dialect"),
        "incompat flags": (_raw_frame(0, b"\x01", incompat=0x02), "unknown incompat flags 0x02"),
        "signed, no signature": (_raw_frame(0, b"\x01", incompat=0x01), "cut short"),
    }
    for name, (data, text) in cases.items():
        with pytest.raises(DecodeError, match=text.replace("(", r"\(").replace(")", r"\)")):
            decode_datagram(data)
        # Refused here, then the link's fallback: pymavlink decodes MAVLink 1 and counts
        # what is wrong with everything else, the same with the fast path as without.
        fast, fast_stats = _feed_all(True, [data])
        assert (fast, fast_stats) == _feed_all(False, [data]), name
        bad = fast_stats["garbage"] + fast_stats["bad_crc"] + fast_stats["unknown_ids"]
        assert (bad == 0) == (name == "MAVLink 1"), name


def test_random_corruption_never_crashes_and_never_decodes_differently() -> None:
    """Flipped, cut, inserted and appended bytes: either refused (``DecodeError``) or,
    when the damage still leaves clean frames (a byte of a signature), pymavlink's
    messages exactly."""
    rng = random.Random("fuzz")
    mav = mavlink2.MAVLink(None, srcSystem=9, srcComponent=1)
    signer = Signer(SigningConfig(KEY, 1), wall_clock=lambda: 1_800_000_000.0)
    refused = decoded = 0
    for k in range(3000):
        ids = [rng.choice(TYPES) for _ in range(rng.randrange(1, 3))]
        data = bytearray(
            b"".join(_pymavlink_frame(rng, i, mav, signer if k % 3 == 0 else None) for i in ids)
        )
        for _ in range(rng.randrange(1, 4)):
            op = rng.randrange(4)
            pos = rng.randrange(len(data) + 1)
            if op == 0 and data:
                data[min(pos, len(data) - 1)] ^= 1 << rng.randrange(8)
            elif op == 1:
                del data[pos:]
            elif op == 2:
                data[pos:pos] = rng.randbytes(rng.randrange(1, 4))
            else:
                data += rng.randbytes(rng.randrange(1, 20))
        ref = _reference(bytes(data))
        try:
            fast = decode_datagram(bytes(data))
        except DecodeError as exc:
            assert "of the datagram" in str(exc)
            refused += 1
            continue
        decoded += 1
        assert _clean(ref)
        _same(fast, ref)
    assert refused > 2000 and decoded > 0


def _mixed_datagrams() -> list[bytes]:
    rng = random.Random("mixed")
    mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    out = []
    for k in range(400):
        common = (0, 30, 33, 32, 1, 245, 77, 22, 253, 242)  # what a vehicle streams
        ids = [rng.choice(common) for _ in range(rng.randrange(1, 3))]
        buf = bytearray(b"".join(_pymavlink_frame(rng, i, mav, None) for i in ids))
        if k % 4 == 0:
            buf[rng.randrange(len(buf))] ^= 0x10
        elif k % 7 == 0:
            del buf[rng.randrange(len(buf)) :]
        elif k % 11 == 0:
            buf = bytearray(b"\xfe\x00") + buf
        out.append(bytes(buf))
    out.append(_raw_frame(60123, b"\x01", crc_extra=0))
    out.append(b"")
    return out


def _feed_all(fast: bool, datagrams: list[bytes]) -> tuple[list[tuple[Any, ...]], dict[str, int]]:
    seen: list[tuple[Any, ...]] = []
    frames: list[bytes] = []

    def handler(msg: Any, link: MavLink, addr: Any) -> None:
        seen.append((addr, msg.get_type(), {k: _norm(v) for k, v in vars(msg).items()}))

    link = MavLink("udpin:127.0.0.1:0", handler, recorder=frames.append)
    link.fast_decode = fast
    for k, data in enumerate(datagrams):
        link.feed(data, ("127.0.0.1", 14550 + k % 3), datagram=True)
    seen.append(("recorded", tuple(frames)))
    return seen, link.stats.as_dict()


def test_a_link_dispatches_and_counts_the_same_with_and_without_the_fast_path() -> None:
    datagrams = _mixed_datagrams()
    fast, fast_stats = _feed_all(True, datagrams)
    slow, slow_stats = _feed_all(False, datagrams)
    assert fast == slow
    assert fast_stats == slow_stats
    assert slow_stats["received"] > 300 and slow_stats["bad_crc"] > 10
    assert slow_stats["garbage"] > 10 and slow_stats["unknown_ids"] >= 1


async def test_real_datagrams_on_loopback_reach_the_handler_decoded_fast() -> None:
    got: list[Any] = []
    arrived = asyncio.Event()

    def handler(msg: Any, link: MavLink, addr: Any) -> None:
        got.append(msg)
        if len(got) == 3:
            arrived.set()

    async with MavLink("udpin:127.0.0.1:0", handler) as link:
        assert link.local_address is not None
        mav = mavlink2.MAVLink(None, srcSystem=4, srcComponent=1)
        frames = [
            bytes(mav.heartbeat_encode(2, 12, 0, 0, 4).pack(mav)),
            bytes(mav.attitude_encode(10, 0.1, -0.2, 3.0, 0.0, 0.0, 0.5).pack(mav)),
            bytes(
                mav.global_position_int_encode(
                    10, 473977418, 85455938, 500_000, 1, 2, -3, 4, 5
                ).pack(mav)
            ),
        ]
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            for f in frames:
                s.sendto(f, link.local_address)
            async with asyncio.timeout(10):
                await arrived.wait()
    assert [m.get_type() for m in got] == ["HEARTBEAT", "ATTITUDE", "GLOBAL_POSITION_INT"]
    _same(got, [m for f in frames for m in _reference(f)])
    assert link.stats.received == 3 and link.stats.garbage == 0
