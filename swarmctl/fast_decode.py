"""MAVLink 2 datagrams decoded without pymavlink's parser: the bridge's receive path.

Every UDP datagram the bridge receives goes through pymavlink's ``parse_buffer``: one
``parse_char`` per frame, a ``bytearray`` grown and sliced, the header unpacked twice, an
``x25crc`` object, the generic ``decode`` and its checks; with about 21 datagrams a
lockstep tick that was most of the "MAVLink decoding" share issue 11's profile gives the
bridge. :func:`decode_datagram` makes the same message objects in a few C calls a frame:
the header with one ``struct.Struct``, the CRC with the function the dialect's ``x25crc``
calls (``fastcrc``'s ``mcrf4xx`` when installed, else ``x25crc`` itself) and the type's
``crc_extra``, the payload with the type's own precompiled ``unpacker``, padded and cut as
pymavlink pads and cuts it, the fields put in declaration order, arrays grouped and strings
cut at their first trailing NUL as ``MAVLink.decode`` does.

It takes only the clean case: one or more whole MAVLink 2 frames back to back and
nothing else, each of a message type of the dialect, with only the signed incompat flag,
and a valid CRC. Anything else (MAVLink 1, garbage, a bad CRC, an unknown message id, a
frame cut short, a frame too long for the datagram, unknown incompat flags) raises
:class:`DecodeError` saying what and where, and nothing of the datagram is returned: the
caller hands the whole datagram to pymavlink's robust parser, which counts what is wrong
exactly as before. So the messages the link dispatches, and its counters, are the same
with or without this path.

The objects are pymavlink's own classes with the attributes ``decode`` sets: the fields,
``_header`` (a ``MAVLink_header``), ``_msgbuf`` (the frame as a ``bytearray``, signature
block included), ``_payload`` (``msgbuf[6:-(2 + signature length)]``, as pymavlink slices
it), ``_crc``, and ``_signed`` False (the link's parser holds no key: signatures are the
:class:`~swarmcore.signing.Verifier`'s to check, on ``get_msgbuf()``).
``tests/test_fast_decode.py`` checks every message type of the dialect against
pymavlink on random values, signed and not, several frames a datagram, and every kind
of malformed input.
"""

from __future__ import annotations

import struct
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

__all__ = ["DecodeError", "decode_datagram"]

_MAGIC_V2 = 253
_HEADER_LEN = 10
_SIG_LEN = mavlink2.MAVLINK_SIGNATURE_BLOCK_LEN
_IFLAG_SIGNED = mavlink2.MAVLINK_IFLAG_SIGNED
_HEADER = struct.Struct("<BBBBBBBHB")
_CRC = struct.Struct("<H")
_Header = mavlink2.MAVLink_header


class DecodeError(ValueError):
    """A datagram that is not whole, valid MAVLink 2 frames of known types."""

    def __init__(self, offset: int, problem: str) -> None:
        super().__init__(f"byte {offset} of the datagram: {problem}")
        self.offset = offset
        self.problem = problem


class _Plan:
    """How ``MAVLink.decode`` turns one message type's payload into its fields."""

    __slots__ = ("arrays", "cls", "crc_extra", "order", "size", "strings", "unpack")

    def __init__(self, cls: Any) -> None:
        self.cls = cls
        self.crc_extra = bytes((cls.crc_extra,))
        self.unpack = cls.unpacker.unpack
        self.size = cls.unpacker.size
        order_map, len_map = list(cls.orders), list(cls.lengths)
        # Fields in declaration order: a struct item each, or (start, length) of an array
        # (``decode`` groups an array's items unless it is one ``Ns`` string item).
        self.order: tuple[int, ...] | None = None
        self.arrays: tuple[tuple[int, int], ...] | None = None
        if sum(len_map) == len(len_map):
            self.order = tuple(order_map[i] for i in range(len(order_map)))
        else:
            self.arrays = tuple((sum(len_map[:order]), len_map[order]) for order in order_map)
        self.strings = "s" in cls.unpacker.format  # char[] fields: cut at the NULs


def _plans() -> dict[int, _Plan]:
    return {msg_id: _Plan(cls) for msg_id, cls in mavlink2.mavlink_map.items()}


_PLANS = _plans()


def _crc16_fast(data: bytes) -> int:
    return int(mavlink2.mcrf4xx(data, 0xFFFF))


def _crc16_slow(data: bytes) -> int:
    return int(mavlink2.x25crc(data).crc)


#: pymavlink's CRC: its x25crc, or the fastcrc function that x25crc calls when installed
_crc16 = _crc16_fast if mavlink2.mcrf4xx is not None else _crc16_slow


def decode_datagram(data: bytes | bytearray) -> list[Any]:
    """The messages of ``data``, equal to what pymavlink's ``parse_buffer`` returns for
    it (attribute for attribute), or :class:`DecodeError` when ``data`` is anything but
    whole, valid MAVLink 2 frames of the dialect's types (an empty datagram: none)."""
    out: list[Any] = []
    n = len(data)
    i = 0
    plans = _PLANS
    unpack_header = _HEADER.unpack_from
    crc16 = _crc16
    check_crc = not mavlink2.MAVLINK_IGNORE_CRC
    while i < n:
        if data[i] != _MAGIC_V2:
            raise DecodeError(i, f"0x{data[i]:02x} is not the MAVLink 2 magic 0xfd")
        if n - i < _HEADER_LEN:
            raise DecodeError(i, f"a header cut short ({n - i} of {_HEADER_LEN} bytes)")
        _, mlen, incompat, compat, seq, sysid, compid, id_lo, id_hi = unpack_header(data, i)
        if incompat & ~_IFLAG_SIGNED:
            raise DecodeError(i, f"unknown incompat flags 0x{incompat:02x}")
        sig_len = _SIG_LEN if incompat & _IFLAG_SIGNED else 0
        end_payload = i + _HEADER_LEN + mlen
        end = end_payload + 2 + sig_len
        if end > n:
            raise DecodeError(i, f"a frame of {end - i} bytes cut short at {n - i}")
        msg_id = id_lo | id_hi << 16
        plan = plans.get(msg_id)
        if plan is None:
            raise DecodeError(i, f"message id {msg_id} is not in the dialect")
        crc = _CRC.unpack_from(data, end_payload)[0]
        if check_crc and crc != crc16(bytes(data[i + 1 : end_payload]) + plan.crc_extra):
            raise DecodeError(i, f"bad CRC 0x{crc:04x} in message id {msg_id}")
        payload = bytes(data[i + _HEADER_LEN : end_payload])
        size = plan.size
        if mlen < size:
            payload += bytes(size - mlen)  # MAVLink 2 cut the trailing zeros
        elif mlen > size:
            payload = payload[:size]
        t = plan.unpack(payload)
        if plan.order is not None:
            fields = [t[o] for o in plan.order]
        else:
            fields = []
            assert plan.arrays is not None
            for tip, length in plan.arrays:
                item = t[tip]
                if length == 1 or isinstance(item, bytes):
                    fields.append(item)
                else:
                    fields.append(list(t[tip : tip + length]))
        if plan.strings:
            fields = [f.rstrip(b"\x00") if isinstance(f, bytes) else f for f in fields]
        msg = plan.cls(*fields)
        frame = bytearray(data[i:end])
        msg._signed = False
        msg._msgbuf = frame
        msg._payload = frame[6 : -(2 + sig_len)]
        msg._crc = crc
        msg._header = _Header(msg_id, incompat, compat, mlen, seq, sysid, compid)
        out.append(msg)
        i = end
    return out
