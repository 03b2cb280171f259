"""SET_ATTITUDE_TARGET frames without a pymavlink message object: the tick's send path.

The controller sends one SET_ATTITUDE_TARGET per streaming pursuer per tick; through
pymavlink that is a message object, its generic ``MAVLink_message._pack`` (a header
object, a ``bytearray`` grown field by field, the CRC and the signature) and the link's
``encode``: about 20 us a frame on this loaded host, and with the send three quarters of
a 200-pursuer tick in the profile that issue 11 quotes.
:class:`AttitudeTargetEncoder` builds the same bytes in a few C calls: the payload with
the dialect's own precompiled ``struct.Struct`` (``MAVLink_set_attitude_target_message
.unpacker``, the one pymavlink packs with), the MAVLink 2 header with one ``Struct``, the
CRC with the function the dialect's ``x25crc`` calls (``fastcrc``'s ``mcrf4xx`` when
installed, else ``x25crc`` itself) and the message's ``crc_extra``, and the signature
from a SHA-256 state keyed once.

:meth:`AttitudeTargetEncoder.encode_many` packs a whole tick's frames of one link at once:
the headers and payloads of all pursuers as one numpy record array (the same
little-endian layout, the floats cast to float32 as ``struct`` casts them), and per frame
only a slice, the CRC and, signed, the signature.

Both are byte-for-byte ``msg.pack(mav)`` (what :meth:`swarmctl.link.MavLink.encode` does),
``tests/test_fast_encode.py`` checks it on random values, signed and not, across the
sequence wrap:

- MAVLink 2 only; the payload's trailing zero bytes are cut (at least one byte stays),
  and the length byte says what is left, as pymavlink's ``_pack`` does;
- the sequence number is the pymavlink encoder's own ``mav.seq``, read and advanced
  here, so the link's other messages (commands, heartbeats) and these share one
  sequence;
- signed with the link's :class:`~swarmcore.signing.Signer` (its strictly increasing
  timestamps are the same ones :meth:`Signer.pack` uses, so fast and normal sends stay
  monotonic together), or, without one, with pymavlink's own signing state when
  ``mav.signing.sign_outgoing`` is on (its ``timestamp`` advanced as ``sign_packet``
  advances it).
"""

from __future__ import annotations

import hashlib
import struct
from collections.abc import Sequence
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from swarmcore.signing import Signer

__all__ = ["BATCH_MIN", "AttitudeTargetEncoder"]

#: Fewer frames than this go through :meth:`AttitudeTargetEncoder.encode` one by one
#: (measured: the record array costs about 40 us fixed, a frame by itself about 5 us).
BATCH_MIN = 16

_MSG = mavlink2.MAVLink_set_attitude_target_message
_HEADER = struct.Struct("<BBBBBBBHB")  # pymavlink's MAVLink_header.pack, MAVLink 2
_CRC = struct.Struct("<H")
_SIG_HEAD = struct.Struct("<BQ")  # link id, timestamp: the first 7 bytes go on the wire
_MAGIC_V2 = 253
_IFLAG_SIGNED = mavlink2.MAVLINK_IFLAG_SIGNED
#: The MAVLink 2 header and SET_ATTITUDE_TARGET's payload (wire order), packed.
_RECORD = np.dtype(
    [
        ("magic", "u1"), ("len", "u1"), ("incompat", "u1"), ("compat", "u1"), ("seq", "u1"),
        ("sysid", "u1"), ("compid", "u1"), ("msgid", "<u2"), ("msgid_hi", "u1"),
        ("time_boot_ms", "<u4"), ("q", "<f4", (4,)), ("rates", "<f4", (3,)), ("thrust", "<f4"),
        ("target_system", "u1"), ("target_component", "u1"), ("type_mask", "u1"),
    ]
)  # fmt: skip
assert _RECORD.itemsize == _HEADER.size + _MSG.unpacker.size


class AttitudeTargetEncoder:
    """Packs SET_ATTITUDE_TARGET as ``mav`` would (its identity, its sequence), signed
    with ``signer`` when given."""

    def __init__(self, mav: Any, signer: Signer | None = None) -> None:
        self.mav = mav
        self.signer = signer
        self._payload = _MSG.unpacker.pack
        self._crc_extra = bytes((_MSG.crc_extra,))
        self._id_lo = _MSG.id & 0xFFFF
        self._id_hi = _MSG.id >> 16
        self._keyed = hashlib.sha256(signer.config.key) if signer is not None else None

    def encode(
        self,
        time_boot_ms: int,
        target_system: int,
        target_component: int,
        type_mask: int,
        q: Sequence[float],
        body_roll_rate: float,
        body_pitch_rate: float,
        body_yaw_rate: float,
        thrust: float,
    ) -> bytes:
        """One frame, the arguments as ``mav.set_attitude_target_encode`` takes them; the
        encoder's sequence number advances by one."""
        payload = self._payload(
            time_boot_ms, q[0], q[1], q[2], q[3], body_roll_rate, body_pitch_rate,
            body_yaw_rate, thrust, target_system, target_component, type_mask,
        )  # fmt: skip
        if payload[-1] == 0:
            payload = payload.rstrip(b"\x00") or b"\x00"
        mav = self.mav
        signer = self.signer
        native = mav.signing.sign_outgoing and signer is None
        signed = signer is not None or native
        seq = mav.seq
        mav.seq = (seq + 1) % 256
        frame = _HEADER.pack(
            _MAGIC_V2, len(payload), _IFLAG_SIGNED if signed else 0, 0, seq,
            mav.srcSystem, mav.srcComponent, self._id_lo, self._id_hi,
        ) + payload  # fmt: skip
        frame += _CRC.pack(_crc16(frame[1:] + self._crc_extra))
        return self._sign(frame) if signed else frame

    def encode_many(
        self,
        time_boot_ms: int,
        target_system: Sequence[int] | np.ndarray,
        target_component: Sequence[int] | np.ndarray,
        type_mask: int,
        q: np.ndarray,
        thrust: np.ndarray,
    ) -> list[bytes]:
        """The frames of ``len(target_system)`` setpoints, body rates zero, as many
        :meth:`encode` calls would make them (the same sequence numbers, in order, and
        signatures); ``q`` is ``(n, 4)``."""
        n = len(target_system)
        mav = self.mav
        if type_mask == 0 or n < BATCH_MIN:
            # A payload that may be cut short, or too few frames to repay the record
            # array's fixed cost (tens of microseconds): frame by frame.
            ql, tl = np.asarray(q).tolist(), np.asarray(thrust).tolist()
            ts, tc = np.asarray(target_system).tolist(), np.asarray(target_component).tolist()
            return [
                self.encode(time_boot_ms, ts[i], tc[i], type_mask, ql[i], 0.0, 0.0, 0.0, tl[i])
                for i in range(n)
            ]
        signer = self.signer
        native = mav.signing.sign_outgoing and signer is None
        signed = signer is not None or native
        rec = np.zeros(n, _RECORD)
        rec["magic"] = _MAGIC_V2
        rec["len"] = _MSG.unpacker.size  # type_mask, the last byte, is not zero: no cut
        rec["incompat"] = _IFLAG_SIGNED if signed else 0
        rec["seq"] = (mav.seq + np.arange(n)) % 256
        mav.seq = (mav.seq + n) % 256
        rec["sysid"] = mav.srcSystem
        rec["compid"] = mav.srcComponent
        rec["msgid"] = self._id_lo
        rec["msgid_hi"] = self._id_hi
        rec["time_boot_ms"] = time_boot_ms
        rec["q"] = q
        rec["thrust"] = thrust
        rec["target_system"] = target_system
        rec["target_component"] = target_component
        rec["type_mask"] = type_mask
        buf = rec.tobytes()
        size = _RECORD.itemsize
        extra = self._crc_extra
        crc16 = _crc16
        pack_crc = _CRC.pack
        frames = []
        for i in range(0, n * size, size):
            body = buf[i : i + size]
            frames.append(body + pack_crc(crc16(body[1:] + extra)))
        if signed:
            frames = [self._sign(f) for f in frames]
        return frames

    def _sign(self, frame: bytes) -> bytes:
        """``frame`` (its signed flag set) with its signature block, as :meth:`encode`."""
        signer = self.signer
        if signer is not None:
            assert self._keyed is not None
            frame += _SIG_HEAD.pack(signer.config.link_id, signer.timestamp())[:7]
            h = self._keyed.copy()
        else:
            s = self.mav.signing
            frame += _SIG_HEAD.pack(s.link_id, s.timestamp)[:7]
            s.timestamp += 1
            h = hashlib.sha256(s.secret_key)
        h.update(frame)
        return frame + h.digest()[:6]


def _crc16_fast(data: bytes) -> int:
    return int(mavlink2.mcrf4xx(data, 0xFFFF))


def _crc16_slow(data: bytes) -> int:
    return int(mavlink2.x25crc(data).crc)


#: pymavlink's CRC: its x25crc, or the fastcrc function that x25crc calls when installed
_crc16 = _crc16_fast if mavlink2.mcrf4xx is not None else _crc16_slow
