"""MAVLink 2 message signing, shared by the mock SITL and the bridge.

The wire format (MAVLink 2 signing specification): a signed frame has incompatibility
flag 0x01 set and ends in a 13-byte signature block::

    link id (1) | timestamp (6, little endian, 10 us units since 2015-01-01 GMT) |
    signature (6) = first 6 bytes of SHA-256(secret_key(32) + header + payload + crc
                                             + link id + timestamp)

The header in the hash starts at the magic byte (0xFD), as the C library hashes it.

Why a verifier of our own: pymavlink's ``MAVLink.check_signature`` stores the stream's
timestamp *before* it compares the signature, so a single forged frame with a future
timestamp (no key needed) makes every later genuine frame of that stream look replayed:
the genuine link is locked out. The C library (``mavlink_signature_check``) and this
module compare the signature first and only then apply the replay rule. With signing
on, unsigned frames and every MAVLink 1 frame (which cannot carry a signature: the
downgrade of CVE-2020-10283) are refused.

Encoding side: pymavlink's ``sign_packet`` is correct (tests check it against
:meth:`Signer.sign_frame`, written here from the specification), so :meth:`Signer.pack`
lets pymavlink sign and only supplies a strictly increasing timestamp.

Usage::

    cfg = SigningConfig.from_key_file("fleet.key", link_id=1)
    signer, verifier = Signer(cfg), Verifier(cfg)
    buf = signer.pack(msg, mav)            # mav: a pymavlink MAVLink encoder
    verdict = verifier.check(frame_bytes)  # Verdict.ACCEPTED or why not
    verifier.counters.as_dict()
"""

from __future__ import annotations

import enum
import hashlib
import hmac
import struct
import time
from collections.abc import Callable
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as _dialect

from swarmcore.errors import CoreError

__all__ = [
    "EPOCH_2015_UNIX_S",
    "IFLAG_SIGNED",
    "KEY_LEN",
    "SIGNATURE_LEN",
    "Signer",
    "SigningConfig",
    "SigningCounters",
    "SigningError",
    "SigningKeyError",
    "Verdict",
    "Verifier",
    "load_key",
    "parse_key",
    "timestamp_10us",
]

KEY_LEN = 32
SIGNATURE_LEN = 13
IFLAG_SIGNED = 0x01
EPOCH_2015_UNIX_S = 1_420_070_400
HEADER_LEN_V2 = 10
MAGIC_V1 = 0xFE
MAGIC_V2 = 0xFD
# A new stream may start at most one minute behind our own timestamp (the spec's rule).
NEW_STREAM_WINDOW_10US = 60 * 100_000
TIMESTAMP_MAX = (1 << 48) - 1
MAX_KEY_FILE_BYTES = 4096


class SigningError(CoreError):
    """Base class of the signing errors."""


class SigningKeyError(SigningError):
    """A secret key (or its file) is unusable; ``source`` names it, ``problem`` says why."""

    def __init__(self, source: str, problem: str) -> None:
        self.source = source
        self.problem = problem
        super().__init__(f"signing key {source}: {problem}")


def parse_key(data: bytes, source: str = "<key>") -> bytes:
    """A 32-byte secret from a key file's content: 32 raw bytes, or 64 hex characters
    (surrounding whitespace and a trailing newline allowed)."""
    if len(data) == KEY_LEN:
        return bytes(data)
    text = data.strip()
    if len(text) == 2 * KEY_LEN:
        try:
            return bytes.fromhex(text.decode("ascii"))
        except (UnicodeDecodeError, ValueError):
            raise SigningKeyError(source, "64 characters but not hexadecimal") from None
    raise SigningKeyError(
        source,
        f"must be {KEY_LEN} raw bytes or {2 * KEY_LEN} hex characters, got {len(data)} bytes",
    )


def load_key(path: str | Path) -> bytes:
    """Read and check a key file; every problem is a :class:`SigningKeyError`."""
    p = Path(path)
    try:
        with p.open("rb") as fh:
            data = fh.read(MAX_KEY_FILE_BYTES + 1)
    except OSError as exc:
        raise SigningKeyError(str(p), exc.strerror or str(exc)) from exc
    if len(data) > MAX_KEY_FILE_BYTES:
        raise SigningKeyError(str(p), "file too large to be a key")
    key = parse_key(data, str(p))
    if key == bytes(KEY_LEN):
        # An all-zero key is SETUP_SIGNING's "disable signing": never a real secret.
        raise SigningKeyError(str(p), "all zero (that means 'signing off' in MAVLink)")
    return key


def timestamp_10us(unix_s: float) -> int:
    """A signing timestamp: 10 us units since 2015-01-01 00:00 GMT."""
    return max(0, int((unix_s - EPOCH_2015_UNIX_S) * 100_000))


@dataclass(frozen=True)
class SigningConfig:
    """The secret and this end's link id. ``key``: 32 bytes; ``link_id``: 0..255."""

    key: bytes
    link_id: int = 0

    def __post_init__(self) -> None:
        if not isinstance(self.key, bytes) or len(self.key) != KEY_LEN:
            raise SigningKeyError("<config>", f"must be {KEY_LEN} bytes")
        if not (isinstance(self.link_id, int) and 0 <= self.link_id <= 255):
            raise SigningKeyError("<config>", f"link_id {self.link_id!r} is not 0..255")

    @classmethod
    def from_key_file(cls, path: str | Path, link_id: int = 0) -> SigningConfig:
        return cls(load_key(path), link_id)

    def __repr__(self) -> str:  # never print the secret
        return f"SigningConfig(key=<{KEY_LEN} bytes>, link_id={self.link_id})"


class Signer:
    """Signs outgoing frames with strictly increasing timestamps from the wall clock.

    Signing timestamps are wall time (not the simulated clock): both ends of a link must
    agree on "about now" for the new-stream rule, whatever the speedup.
    """

    def __init__(
        self, config: SigningConfig, *, wall_clock: Callable[[], float] = time.time
    ) -> None:
        self.config = config
        self._wall_clock = wall_clock
        self._last = 0

    def timestamp(self) -> int:
        """The next timestamp: now, or one more than the last one, whichever is later."""
        ts = max(self._last + 1, timestamp_10us(self._wall_clock()))
        self._last = min(ts, TIMESTAMP_MAX)
        return self._last

    def pack(self, msg: Any, mav: Any) -> bytes:
        """Pack ``msg`` with the pymavlink encoder ``mav``, signed.

        ``mav``'s signing state is put back afterwards: a key left in it would switch
        on pymavlink's own (flawed) check for whatever that object parses.
        """
        s = mav.signing
        saved = (s.secret_key, s.link_id, s.sign_outgoing, s.timestamp)
        s.secret_key = self.config.key
        s.link_id = self.config.link_id
        s.sign_outgoing = True
        s.timestamp = self.timestamp()
        try:
            return bytes(msg.pack(mav))
        finally:
            s.secret_key, s.link_id, s.sign_outgoing, s.timestamp = saved

    def sign_frame(self, frame: bytes, timestamp: int | None = None) -> bytes:
        """Sign a complete MAVLink 2 frame (signed or not) from the specification:
        set the flag, recompute the CRC over the new header, append the signature."""
        if len(frame) < HEADER_LEN_V2 + 2 or frame[0] != MAGIC_V2:
            raise SigningError("only complete MAVLink 2 frames can be signed")
        plen = frame[1]
        body = bytearray(frame[: HEADER_LEN_V2 + plen])
        if len(body) != HEADER_LEN_V2 + plen:
            raise SigningError("frame shorter than its length byte says")
        msg_id = body[7] | body[8] << 8 | body[9] << 16
        msg_type = _dialect.mavlink_map.get(msg_id)
        if msg_type is None:
            raise SigningError(f"message id {msg_id} has no CRC extra in the dialect")
        body[2] |= IFLAG_SIGNED
        crc = _dialect.x25crc(body[1:])
        crc.accumulate(bytes((msg_type.crc_extra,)))
        body += struct.pack("<H", crc.crc)
        ts = self.timestamp() if timestamp is None else timestamp
        body += struct.pack("<BQ", self.config.link_id, ts)[:7]
        body += _digest(self.config.key, body)
        return bytes(body)


class Verdict(enum.Enum):
    ACCEPTED = "accepted"
    UNSIGNED = "unsigned"  # a MAVLink 2 frame without a signature
    MAVLINK1 = "mavlink1"  # can never be signed: refused while signing is on
    BAD_SIGNATURE = "bad_signature"  # wrong key, altered frame, forged
    REPLAYED = "replayed"  # correctly signed, timestamp not newer than its stream's
    MALFORMED = "malformed"  # not a complete frame at all


@dataclass
class SigningCounters:
    """One count per verdict; they add up to the frames checked."""

    accepted: int = 0
    unsigned: int = 0
    mavlink1: int = 0
    bad_signature: int = 0
    replayed: int = 0
    malformed: int = 0

    def count(self, verdict: Verdict) -> None:
        setattr(self, verdict.value, getattr(self, verdict.value) + 1)

    @property
    def rejected(self) -> int:
        return self.total - self.accepted

    @property
    def total(self) -> int:
        return sum(getattr(self, f.name) for f in fields(self))

    def as_dict(self) -> dict[str, int]:
        return {f.name: getattr(self, f.name) for f in fields(self)}


class Verifier:
    """Checks incoming frames: signature first, then the replay rule, per the spec.

    Streams are ``(system id, component id, link id)``; only correctly signed frames
    create or advance one, so without the key nobody can add streams or move their
    timestamps.
    """

    def __init__(
        self, config: SigningConfig, *, wall_clock: Callable[[], float] = time.time
    ) -> None:
        self.config = config
        self.counters = SigningCounters()
        self._wall_clock = wall_clock
        self._streams: dict[tuple[int, int, int], int] = {}
        self._highest = 0  # the highest timestamp accepted from anyone

    def local_timestamp(self) -> int:
        return max(self._highest, timestamp_10us(self._wall_clock()))

    def check(self, frame: bytes | bytearray) -> Verdict:
        """The verdict on one complete frame (as parsed: header to signature); counted."""
        verdict = self._verdict(frame)
        self.counters.count(verdict)
        return verdict

    def _verdict(self, frame: bytes | bytearray) -> Verdict:
        if len(frame) < 1:
            return Verdict.MALFORMED
        if frame[0] == MAGIC_V1:
            return Verdict.MAVLINK1
        if frame[0] != MAGIC_V2 or len(frame) < HEADER_LEN_V2 + 2:
            return Verdict.MALFORMED
        if not frame[2] & IFLAG_SIGNED:
            return Verdict.UNSIGNED
        if len(frame) != HEADER_LEN_V2 + frame[1] + 2 + SIGNATURE_LEN:
            return Verdict.MALFORMED
        body, sig = bytes(frame[:-6]), bytes(frame[-6:])
        if not hmac.compare_digest(_digest(self.config.key, body), sig):
            return Verdict.BAD_SIGNATURE
        link_id = frame[-SIGNATURE_LEN]
        ts = int.from_bytes(frame[-12:-6], "little")
        stream = (frame[5], frame[6], link_id)
        last = self._streams.get(stream)
        if last is not None:
            if ts <= last:
                return Verdict.REPLAYED
        elif ts + NEW_STREAM_WINDOW_10US < self.local_timestamp():
            return Verdict.REPLAYED  # a "new" stream from over a minute ago: a recording
        self._streams[stream] = ts
        self._highest = max(self._highest, ts)
        return Verdict.ACCEPTED


def _digest(key: bytes, body: bytes | bytearray) -> bytes:
    h = hashlib.sha256()
    h.update(key)
    h.update(body)
    return h.digest()[:6]
