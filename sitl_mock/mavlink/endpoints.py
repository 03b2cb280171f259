"""Asyncio UDP endpoints: datagrams in, MAVLink messages out to a callback.

Every datagram is parsed on its own with a robust pymavlink parser, so garbage, bad
CRCs, unknown message ids and truncated packets are counted and dropped without
disturbing the next datagram. The callback runs inside ``datagram_received``; an
exception it raises is counted and logged, never propagated into the event loop.
"""

from __future__ import annotations

import asyncio
import logging
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass, fields

from sitl_mock.mavlink.dialect import mavlink, new_parser, reset_parser

__all__ = ["LinkCounters", "UdpLink"]

log = logging.getLogger(__name__)

Address = tuple[str, int]
OnMessage = Callable[["UdpLink", mavlink.MAVLink_message, Address], None]
MAX_PEERS = 8


@dataclass
class LinkCounters:
    """What a link received and sent; bad input is counted here, never raised."""

    datagrams_rx: int = 0
    messages_rx: int = 0
    bad_crc: int = 0
    garbage: int = 0  # bytes that are not MAVLink framing, bad lengths, bad flags
    truncated: int = 0  # a datagram ending inside a packet
    unknown_msgid: int = 0
    dispatch_errors: int = 0
    datagrams_tx: int = 0
    tx_errors: int = 0

    def add(self, other: LinkCounters) -> None:
        for f in fields(self):
            setattr(self, f.name, getattr(self, f.name) + getattr(other, f.name))

    def as_dict(self) -> dict[str, int]:
        return {f.name: getattr(self, f.name) for f in fields(self)}


class UdpLink(asyncio.DatagramProtocol):
    """One bound UDP socket of the mock.

    Periodic telemetry goes to ``destination`` (the GCS, or a per-vehicle API port) and
    to every peer that has sent valid MAVLink here (up to ``MAX_PEERS``, most recent
    kept), so a client that only sends (``udpout``) still gets telemetry back. Replies
    go to the address of the request.
    """

    def __init__(self, name: str, destination: Address | None, on_message: OnMessage) -> None:
        self.name = name
        self.destination = destination
        self.on_message = on_message
        self.counters = LinkCounters()
        self.peers: OrderedDict[Address, None] = OrderedDict()
        self.transport: asyncio.DatagramTransport | None = None
        self._parser = new_parser()

    @classmethod
    async def open(
        cls, name: str, bind: Address, destination: Address | None, on_message: OnMessage
    ) -> UdpLink:
        loop = asyncio.get_running_loop()
        link = cls(name, destination, on_message)
        await loop.create_datagram_endpoint(lambda: link, local_addr=bind)
        return link

    @property
    def local_address(self) -> Address:
        if self.transport is None:
            raise RuntimeError(f"link {self.name} is not open")
        host, port = self.transport.get_extra_info("sockname")[:2]
        return host, port

    # ------------------------------------------------------------ asyncio protocol
    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = transport  # type: ignore[assignment]

    def connection_lost(self, exc: Exception | None) -> None:
        self.transport = None

    def error_received(self, exc: Exception) -> None:
        # ICMP port unreachable from a destination nobody listens on: normal for a
        # per-vehicle port without a client.
        self.counters.tx_errors += 1

    def datagram_received(self, data: bytes, addr: Address) -> None:
        c = self.counters
        c.datagrams_rx += 1
        parser = self._parser
        reset_parser(parser)
        try:
            msgs = parser.parse_buffer(data) or []
        except Exception:  # pymavlink raises odd things on odd input; never let it out
            c.garbage += 1
            return
        if parser.buf_len() > 0:
            c.truncated += 1
        valid = False
        for msg in msgs:
            kind = msg.get_type()
            if kind == "BAD_DATA":
                if "CRC" in str(getattr(msg, "reason", "")):
                    c.bad_crc += 1
                else:
                    c.garbage += 1
                continue
            if kind.startswith("UNKNOWN_"):
                c.unknown_msgid += 1
                continue
            c.messages_rx += 1
            valid = True
            try:
                self.on_message(self, msg, addr)
            except Exception:
                c.dispatch_errors += 1
                log.exception("link %s: dispatching %s failed", self.name, kind)
        if valid:
            self._learn(addr)

    def _learn(self, addr: Address) -> None:
        if addr == self.destination:
            return
        self.peers[addr] = None
        self.peers.move_to_end(addr)
        while len(self.peers) > MAX_PEERS:
            self.peers.popitem(last=False)

    # ------------------------------------------------------------ sending
    def send_to(self, buf: bytes, addr: Address) -> None:
        if self.transport is None or self.transport.is_closing():
            return
        try:
            self.transport.sendto(buf, addr)
            self.counters.datagrams_tx += 1
        except OSError:
            self.counters.tx_errors += 1

    def broadcast(self, buf: bytes) -> None:
        """Send to the destination and every known peer."""
        if self.destination is not None:
            self.send_to(buf, self.destination)
        for peer in self.peers:
            self.send_to(buf, peer)

    def close(self) -> None:
        if self.transport is not None:
            self.transport.close()
