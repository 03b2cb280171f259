"""Asyncio UDP endpoints: datagrams in, MAVLink messages out to a callback.

Every datagram is parsed on its own with a robust pymavlink parser, so garbage, bad
CRCs, unknown message ids and truncated packets are counted and dropped without
disturbing the next datagram. The callback runs inside ``datagram_received``; an
exception it raises is counted and logged, never propagated into the event loop.

With a :class:`~swarmcore.signing.Verifier`, every well-formed frame must also carry a
valid signature (checked after the CRC, before dispatch). With a
:class:`~sitl_mock.mavlink.faults.FaultInjector`, datagrams in and out are lost or
delayed on the simulated clock.

Each received datagram ends in exactly one of ``datagrams_accepted`` (at least one
message dispatched), ``datagrams_ignored`` (well-framed, but nothing dispatched: unknown
ids, refused by signing), ``datagrams_bad`` (no well-formed frame at all) or
``datagrams_lost`` (dropped by the loss fault); delayed ones once they are processed.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import socket
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass, fields

from sitl_mock.mavlink.dialect import mavlink, new_parser, reset_parser
from sitl_mock.mavlink.faults import FaultInjector
from swarmcore.clock import DatagramTally
from swarmcore.signing import Verdict, Verifier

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
    unsigned: int = 0  # signing on: unsigned MAVLink 2 and every MAVLink 1 frame
    bad_signature: int = 0
    replayed: int = 0
    datagrams_accepted: int = 0
    datagrams_ignored: int = 0
    datagrams_bad: int = 0
    datagrams_lost: int = 0
    datagrams_tx: int = 0
    tx_errors: int = 0
    tx_lost: int = 0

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

    def __init__(
        self,
        name: str,
        destination: Address | None,
        on_message: OnMessage,
        *,
        verifier: Verifier | None = None,
        faults: FaultInjector | None = None,
    ) -> None:
        self.name = name
        self.destination = destination
        self.on_message = on_message
        self.verifier = verifier
        self.faults = faults
        self.counters = LinkCounters()
        #: the lockstep clock's count of datagrams in flight (None: real time)
        self.tally: DatagramTally | None = None
        self.peers: OrderedDict[Address, None] = OrderedDict()
        self.transport: asyncio.DatagramTransport | None = None
        self._parser = new_parser()

    @classmethod
    async def open(
        cls,
        name: str,
        bind: Address,
        destination: Address | None,
        on_message: OnMessage,
        *,
        verifier: Verifier | None = None,
        faults: FaultInjector | None = None,
    ) -> UdpLink:
        loop = asyncio.get_running_loop()
        link = cls(name, destination, on_message, verifier=verifier, faults=faults)
        transport, _ = await loop.create_datagram_endpoint(lambda: link, local_addr=bind)
        raw = transport.get_extra_info("socket")
        if raw is not None:
            # A stalled host must not drop a burst of commands in a small kernel buffer.
            with contextlib.suppress(OSError):
                raw.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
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
        if self.tally is not None:
            self.tally.received(addr)
        faults = self.faults
        if faults is not None:
            if faults.lose():
                c.datagrams_lost += 1
                faults.counters.lost_rx += 1
                return
            delay = faults.delay_s((id(self), "rx"))
            if delay > 0.0:
                faults.counters.delayed_rx += 1
                faults.clock.call_later(delay, self._process, data, addr)
                return
        self._process(data, addr)

    def _process(self, data: bytes, addr: Address) -> None:
        c = self.counters
        parser = self._parser
        reset_parser(parser)
        try:
            msgs = parser.parse_buffer(data) or []
        except Exception:  # pymavlink raises odd things on odd input; never let it out
            c.garbage += 1
            c.datagrams_bad += 1
            return
        if parser.buf_len() > 0:
            c.truncated += 1
        framed = False
        valid = False
        for msg in msgs:
            kind = msg.get_type()
            if kind == "BAD_DATA":
                if "CRC" in str(getattr(msg, "reason", "")):
                    c.bad_crc += 1
                else:
                    c.garbage += 1
                continue
            framed = True
            if kind.startswith("UNKNOWN_"):
                c.unknown_msgid += 1
                continue
            if self.verifier is not None and not self._signed_ok(self.verifier, msg):
                continue
            c.messages_rx += 1
            valid = True
            try:
                self.on_message(self, msg, addr)
            except Exception:
                c.dispatch_errors += 1
                log.exception("link %s: dispatching %s failed", self.name, kind)
        if valid:
            c.datagrams_accepted += 1
            self._learn(addr)
        elif framed:
            c.datagrams_ignored += 1
        else:
            c.datagrams_bad += 1

    def _signed_ok(self, verifier: Verifier, msg: mavlink.MAVLink_message) -> bool:
        """Signing on: the frame as received (CRC already checked) must verify."""
        verdict = verifier.check(msg.get_msgbuf())
        if verdict is Verdict.ACCEPTED:
            return True
        c = self.counters
        if verdict is Verdict.BAD_SIGNATURE:
            c.bad_signature += 1
        elif verdict is Verdict.REPLAYED:
            c.replayed += 1
        else:
            c.unsigned += 1  # unsigned, MAVLink 1 (never signable), or a malformed block
        return False

    def _learn(self, addr: Address) -> None:
        if addr == self.destination:
            return
        self.peers[addr] = None
        self.peers.move_to_end(addr)
        while len(self.peers) > MAX_PEERS:
            self.peers.popitem(last=False)

    # ------------------------------------------------------------ sending
    def send_to(self, buf: bytes, addr: Address) -> None:
        faults = self.faults
        if faults is not None:
            if faults.lose():
                self.counters.tx_lost += 1
                faults.counters.lost_tx += 1
                return
            delay = faults.delay_s((id(self), "tx", addr))
            if delay > 0.0:
                faults.counters.delayed_tx += 1
                faults.clock.call_later(delay, self._send_now, buf, addr)
                return
        self._send_now(buf, addr)

    def _send_now(self, buf: bytes, addr: Address) -> None:
        if self.transport is None or self.transport.is_closing():
            return
        try:
            self.transport.sendto(buf, addr)
            self.counters.datagrams_tx += 1
            if self.tally is not None:
                self.tally.sent(addr)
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
