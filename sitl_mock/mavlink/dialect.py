"""The MAVLink 2 dialect the mock speaks, imported once.

``MAVLINK20`` must be set before pymavlink picks a wire version for ``mavutil``; the
generated v20 dialect module always frames MAVLink 2, and ``ardupilotmega`` is a superset
of ``common`` (so MAVProxy's ArduPilot-specific requests decode instead of landing in the
unknown-id counter).

:meth:`Encoder.pack` frames the telemetry the mock streams (and every other unsigned
message type without arrays or strings) itself: the payload with the type's own
``unpacker``, the header with one ``struct``, the CRC with the function pymavlink's
``x25crc`` calls; the same bytes as ``msg.pack`` (``tests/test_sitl_fast_pack.py`` checks
every such type), a few microseconds instead of pymavlink's generic ``_pack``.
"""

from __future__ import annotations

import operator
import os
import struct
from collections.abc import Callable
from typing import Any

os.environ.setdefault("MAVLINK20", "1")

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from swarmcore.signing import Signer

__all__ = ["Encoder", "mavlink", "new_parser"]

_HEADER = struct.Struct("<BBBBBBBHB")  # MAVLink_header.pack, MAVLink 2
_CRC = struct.Struct("<H")


class _Packing:
    """How pymavlink packs one message type without arrays or strings: its generated
    ``pack`` is ``unpacker.pack`` of the fields in wire order (``ordered_fieldnames``),
    then ``MAVLink_message._pack``'s framing."""

    __slots__ = ("crc_extra", "fields", "id_hi", "id_lo", "payload")

    def __init__(self, cls: Any) -> None:
        getter = operator.attrgetter(*cls.ordered_fieldnames)
        one = len(cls.ordered_fieldnames) == 1
        self.fields: Callable[[Any], tuple[Any, ...]] = (lambda m: (getter(m),)) if one else getter
        self.payload = cls.unpacker.pack
        self.crc_extra = bytes((cls.crc_extra,))
        self.id_lo, self.id_hi = cls.id & 0xFFFF, cls.id >> 16


def _packings() -> dict[type, _Packing]:
    out = {}
    for cls in mavlink.mavlink_map.values():
        fmt = cls.unpacker.format
        if sum(cls.lengths) == len(cls.lengths) and "s" not in fmt and "c" not in fmt:
            out[cls] = _Packing(cls)
    return out


#: message class -> its packing, for the types :meth:`Encoder.pack` frames itself
_PACKINGS = _packings()
#: pymavlink's x25crc calls fastcrc's mcrf4xx when it is installed: the same CRC
_FASTCRC = mavlink.mcrf4xx is not None


class Encoder:
    """One vehicle's outgoing MAVLink stream: its system id, component 1, its sequence.

    A message is packed once and the same bytes go to every link of the vehicle, so each
    link sees one contiguous sequence (MAVSDK and QGC count gaps as packet loss).
    With a ``signer`` every frame is signed (one signature, valid on every link).
    """

    def __init__(self, system_id: int, component_id: int = 1, signer: Signer | None = None) -> None:
        self.mav = mavlink.MAVLink(None, srcSystem=system_id, srcComponent=component_id)
        self.system_id = system_id
        self.signer = signer

    #: unsigned messages without arrays or strings framed here, byte for byte as
    #: pymavlink frames them (False: every message through ``msg.pack``, the baseline)
    fast = True

    def pack(self, msg: mavlink.MAVLink_message) -> bytes:
        mav = self.mav
        packing = _PACKINGS.get(type(msg)) if self.fast else None
        if self.signer is not None:
            buf = self.signer.pack(msg, mav)
        elif packing is None or mav.signing.sign_outgoing:
            buf = bytes(msg.pack(mav))
        else:
            # MAVLink 2 cuts the payload's trailing zeros (one byte stays), as _pack does.
            payload = packing.payload(*packing.fields(msg)).rstrip(b"\x00") or b"\x00"
            head = _HEADER.pack(
                253, len(payload), 0, 0, mav.seq, mav.srcSystem, mav.srcComponent,
                packing.id_lo, packing.id_hi,
            )  # fmt: skip
            body = head + payload
            crc = (
                mavlink.mcrf4xx(body[1:] + packing.crc_extra, 0xFFFF)
                if _FASTCRC
                else (mavlink.x25crc(body[1:] + packing.crc_extra).crc)
            )
            buf = body + _CRC.pack(crc)
        mav.seq = (mav.seq + 1) % 256
        return buf


def new_parser() -> mavlink.MAVLink:
    """A parser that returns bad data as ``MAVLink_bad_data`` instead of raising."""
    parser = mavlink.MAVLink(None, srcSystem=0, srcComponent=0)
    parser.robust_parsing = True
    return parser


def reset_parser(parser: mavlink.MAVLink) -> None:
    """Forget any partial packet: every UDP datagram is parsed on its own, so a truncated
    datagram cannot swallow the start of the next one."""
    parser.buf = bytearray()
    parser.buf_index = 0
    parser.expected_length = mavlink.HEADER_LEN_V1 + 2
    parser.have_prefix_error = False
