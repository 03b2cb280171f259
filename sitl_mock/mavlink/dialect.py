"""The MAVLink 2 dialect the mock speaks, imported once.

``MAVLINK20`` must be set before pymavlink picks a wire version for ``mavutil``; the
generated v20 dialect module always frames MAVLink 2, and ``ardupilotmega`` is a superset
of ``common`` (so MAVProxy's ArduPilot-specific requests decode instead of landing in the
unknown-id counter).
"""

from __future__ import annotations

import os

os.environ.setdefault("MAVLINK20", "1")

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from swarmcore.signing import Signer

__all__ = ["Encoder", "mavlink", "new_parser"]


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

    def pack(self, msg: mavlink.MAVLink_message) -> bytes:
        if self.signer is not None:
            buf = self.signer.pack(msg, self.mav)
        else:
            buf = bytes(msg.pack(self.mav))
        self.mav.seq = (self.mav.seq + 1) % 256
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
