"""MAVLink 2 signing (``swarmcore.signing``): the wire format, the verifier's order of
checks (signature before timestamp), replay, downgrade refusal and key files."""

from __future__ import annotations

import hashlib
import struct
from pathlib import Path

import pytest

from sitl_mock.mavlink.dialect import mavlink
from swarmcore.signing import (
    EPOCH_2015_UNIX_S,
    IFLAG_SIGNED,
    SIGNATURE_LEN,
    Signer,
    SigningConfig,
    SigningError,
    SigningKeyError,
    Verdict,
    Verifier,
    load_key,
    timestamp_10us,
)

KEY = bytes(range(1, 33))
OTHER_KEY = bytes(range(101, 133))
T0_UNIX_S = 1_800_000_000.0  # a fixed wall clock: tests never depend on today's date


def _clock(t: list[float]):  # type: ignore[no-untyped-def]
    return lambda: t[0]


def _heartbeat() -> mavlink.MAVLink_message:
    return mavlink.MAVLink_heartbeat_message(2, 12, 0, 0, 4, 3)


def _attitude_target() -> mavlink.MAVLink_message:
    return mavlink.MAVLink_set_attitude_target_message(
        0, 1, 1, 7, [0.9, 0.1, 0.2, 0.3], 0, 0, 0, 0.6
    )


def _unsigned(msg: mavlink.MAVLink_message, sysid: int = 255, mavlink1: bool = False) -> bytes:
    return bytes(msg.pack(mavlink.MAVLink(None, sysid, 190), force_mavlink1=mavlink1))


def _signer(key: bytes = KEY, link_id: int = 3, t: list[float] | None = None) -> Signer:
    return Signer(SigningConfig(key, link_id), wall_clock=_clock(t or [T0_UNIX_S]))


def _verifier(t: list[float] | None = None) -> Verifier:
    return Verifier(SigningConfig(KEY, 0), wall_clock=_clock(t or [T0_UNIX_S]))


def test_signature_block_follows_the_specification() -> None:
    signer = _signer()
    frame = signer.sign_frame(_unsigned(_attitude_target()), timestamp=0x0102_0304_0506)
    assert frame[2] & IFLAG_SIGNED
    plen = frame[1]
    assert len(frame) == 10 + plen + 2 + SIGNATURE_LEN
    sig_block = frame[-SIGNATURE_LEN:]
    assert sig_block[0] == 3  # link id
    assert sig_block[1:7] == bytes((6, 5, 4, 3, 2, 1))  # 48-bit little-endian timestamp
    expected = hashlib.sha256(KEY + frame[:-6]).digest()[:6]
    assert sig_block[7:] == expected
    # The CRC was recomputed over the flagged header: pymavlink decodes it.
    parsed = mavlink.MAVLink(None).parse_buffer(frame)
    assert parsed is not None and parsed[0].get_type() == "SET_ATTITUDE_TARGET"


def test_pymavlink_signing_matches_ours_and_timestamps_increase() -> None:
    """The encoder side may use pymavlink's signing: it produces the same bytes."""
    signer = _signer()
    mav = mavlink.MAVLink(None, 7, 1)
    frames = [signer.pack(_heartbeat(), mav) for _ in range(3)]
    stamps = [int.from_bytes(f[-12:-6], "little") for f in frames]
    assert stamps[0] == timestamp_10us(T0_UNIX_S)
    assert stamps == sorted(set(stamps))  # strictly increasing, even with a frozen clock
    ours = signer.sign_frame(frames[1], timestamp=stamps[1])
    assert ours == frames[1]
    assert mav.signing.secret_key is None and not mav.signing.sign_outgoing  # left as found
    verifier = _verifier()
    assert [verifier.check(f) for f in frames] == [Verdict.ACCEPTED] * 3


def test_timestamps_are_since_2015() -> None:
    assert timestamp_10us(EPOCH_2015_UNIX_S) == 0
    assert timestamp_10us(EPOCH_2015_UNIX_S + 1.5) == 150_000
    assert timestamp_10us(0.0) == 0


def test_unsigned_mavlink1_and_wrong_key_are_refused() -> None:
    v = _verifier()
    assert v.check(_unsigned(_attitude_target())) is Verdict.UNSIGNED
    assert v.check(_unsigned(_attitude_target(), mavlink1=True)) is Verdict.MAVLINK1
    forged = _signer(OTHER_KEY).sign_frame(_unsigned(_attitude_target()))
    assert v.check(forged) is Verdict.BAD_SIGNATURE
    tampered = bytearray(_signer().sign_frame(_unsigned(_attitude_target())))
    tampered[12] ^= 0x01  # one payload bit after signing
    assert v.check(bytes(tampered)) is Verdict.BAD_SIGNATURE
    assert v.check(b"") is Verdict.MALFORMED
    assert v.check(b"\x00\x01\x02") is Verdict.MALFORMED
    assert v.counters.as_dict() == {
        "accepted": 0,
        "unsigned": 1,
        "mavlink1": 1,
        "bad_signature": 2,
        "replayed": 0,
        "malformed": 2,
    }
    assert v.counters.rejected == v.counters.total == 6


def test_replays_and_stale_new_streams_are_refused() -> None:
    t = [T0_UNIX_S]
    v = _verifier(t)
    signer = _signer(t=t)
    first = signer.sign_frame(_unsigned(_heartbeat()))
    second = signer.sign_frame(_unsigned(_heartbeat()))
    assert v.check(first) is Verdict.ACCEPTED
    assert v.check(second) is Verdict.ACCEPTED
    assert v.check(first) is Verdict.REPLAYED  # older than the stream's last
    assert v.check(second) is Verdict.REPLAYED  # equal is not newer
    # A recording made two minutes ago, from a stream we have not seen: refused.
    old = _signer(link_id=9).sign_frame(
        _unsigned(_heartbeat(), sysid=42), timestamp=timestamp_10us(T0_UNIX_S - 120.0)
    )
    assert v.check(old) is Verdict.REPLAYED
    # 30 s old is inside the spec's one-minute window for a new stream.
    recent = _signer(link_id=9).sign_frame(
        _unsigned(_heartbeat(), sysid=43), timestamp=timestamp_10us(T0_UNIX_S - 30.0)
    )
    assert v.check(recent) is Verdict.ACCEPTED
    assert v.counters.accepted == 3 and v.counters.replayed == 3


def _forged_future(genuine: bytes) -> bytes:
    """Same stream (sysid, compid, link id), timestamp far ahead, garbage signature:
    what an attacker without the key can send."""
    frame = bytearray(genuine)
    far = int.from_bytes(frame[-12:-6], "little") + 10**9
    frame[-12:-6] = struct.pack("<Q", far)[:6]
    frame[-6:] = b"\xaa" * 6
    return bytes(frame)


def test_a_forged_future_timestamp_does_not_lock_out_the_genuine_stream() -> None:
    v = _verifier()
    signer = _signer()
    assert v.check(signer.sign_frame(_unsigned(_attitude_target()))) is Verdict.ACCEPTED
    forged = _forged_future(signer.sign_frame(_unsigned(_attitude_target())))
    assert v.check(forged) is Verdict.BAD_SIGNATURE
    for _ in range(3):  # the genuine stream carries on
        assert v.check(signer.sign_frame(_unsigned(_attitude_target()))) is Verdict.ACCEPTED


def test_pymavlink_own_check_is_locked_out_by_the_same_forgery() -> None:
    """Why we verify ourselves: pymavlink stores the forged timestamp before it
    compares the signature, so it refuses every later genuine frame of the stream.
    If a pymavlink release fixes this, this test fails and the note can go."""
    parser = mavlink.MAVLink(None)
    parser.signing.secret_key = KEY
    signer = _signer()
    sender = mavlink.MAVLink(None, 255, 190)

    def parse(frame: bytes) -> bool:
        try:
            return bool(parser.parse_buffer(frame))
        except mavlink.MAVError:
            return False

    assert parse(signer.pack(_attitude_target(), sender))
    forged = _forged_future(signer.pack(_attitude_target(), sender))
    assert not parse(forged)
    genuine_after = [parse(signer.pack(_attitude_target(), sender)) for _ in range(3)]
    assert genuine_after == [False, False, False]  # locked out


def test_key_files(tmp_path: Path) -> None:
    raw = tmp_path / "raw.key"
    raw.write_bytes(KEY)
    assert load_key(raw) == KEY
    hexed = tmp_path / "hex.key"
    hexed.write_text(KEY.hex().upper() + "\n")
    assert load_key(hexed) == KEY
    assert SigningConfig.from_key_file(hexed, link_id=5) == SigningConfig(KEY, 5)
    assert "01020304" not in repr(SigningConfig(KEY))  # the secret is never printed

    cases = {
        "short.key": (b"abc", "got 3 bytes"),
        "nothex.key": (b"z" * 64, "not hexadecimal"),
        "zero.key": (bytes(32), "all zero"),
        "long.key": (b"0" * 10_000, "too large"),
    }
    for name, (content, problem) in cases.items():
        (tmp_path / name).write_bytes(content)
        with pytest.raises(SigningKeyError) as exc:
            load_key(tmp_path / name)
        assert problem in str(exc.value) and name in exc.value.source
    with pytest.raises(SigningKeyError) as exc:
        load_key(tmp_path / "missing.key")
    assert "missing.key" in str(exc.value)
    with pytest.raises(SigningKeyError):
        SigningConfig(b"short")
    with pytest.raises(SigningKeyError):
        SigningConfig(KEY, link_id=256)
    with pytest.raises(SigningError):
        _signer().sign_frame(_unsigned(_heartbeat(), mavlink1=True))
