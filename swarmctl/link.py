"""The asyncio MAVLink link layer: pymavlink's generated dialect on asyncio endpoints.

One :class:`MavLink` per connection URL, written as mavutil writes them:

- ``udpin:HOST:PORT`` (also ``udp:``): listen; replies go to whoever sent to us, and each
  vehicle is answered at the address its heartbeats come from;
- ``udpout:HOST:PORT``: send to a fixed peer (the PX4 API-link layout, 14540 + i);
- ``tcp:HOST:PORT``: a stream connection.

No thread per vehicle and no blocking call: frames are decoded in the endpoint's
``datagram_received`` / ``data_received`` callbacks with pymavlink's ``parse_buffer`` and
handed to one synchronous ``handler(msg, link, addr)``. A failing handler is logged and
counted; it never kills the loop. Encoding uses one ``MAVLink`` object carrying the
ground station's identity (system 255, component 190 by default), MAVLink 2 only.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import re
import socket
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Literal

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from sitl_mock.signing import Signer, SigningConfig, Verdict, Verifier
from swarmctl.errors import LinkError, LinkUrlError

__all__ = [
    "Address",
    "LinkStats",
    "LinkUrl",
    "MavLink",
    "MessageHandler",
    "mavlink2",
    "parse_link_url",
]

log = logging.getLogger(__name__)

Address = tuple[str, int]
#: ``handler(msg, link, addr)``: called on the event loop for every decoded message.
MessageHandler = Callable[[Any, "MavLink", Address], None]
#: ``recorder(raw_frame)``: every frame received or sent, for the .tlog.
FrameRecorder = Callable[[bytes], None]

GCS_SYSID = 255
GCS_COMPID = 190  # MAV_COMP_ID_MISSIONPLANNER: what ground stations use
RCVBUF_BYTES = 4 << 20

_URL = re.compile(r"^(udpin|udp|udpout|tcp):(\[[^\]]+\]|[^:]+):(\d{1,5})$")


@dataclass(frozen=True)
class LinkUrl:
    kind: Literal["udpin", "udpout", "tcp"]
    host: str
    port: int

    def __str__(self) -> str:
        return f"{self.kind}:{self.host}:{self.port}"


def parse_link_url(url: str) -> LinkUrl:
    """``udpin:0.0.0.0:14550`` -> LinkUrl; anything else is a :class:`LinkUrlError`."""
    m = _URL.match(url.strip())
    if m is None:
        raise LinkUrlError(
            url,
            "expected udpin:HOST:PORT, udpout:HOST:PORT or tcp:HOST:PORT (as mavutil writes them)",
        )
    kind, host, port_text = m.groups()
    port = int(port_text)
    if not 0 <= port <= 65535:
        raise LinkUrlError(url, f"port {port} is out of range 0..65535")
    if kind != "udpin" and kind != "udp" and port == 0:
        raise LinkUrlError(url, "a peer port cannot be 0")
    norm: Literal["udpin", "udpout", "tcp"] = "udpin" if kind == "udp" else kind  # type: ignore[assignment]
    return LinkUrl(norm, host.strip("[]"), port)


@dataclass
class LinkStats:
    """Counters of one link; ``garbage`` includes bad CRCs and bad prefixes."""

    received: int = 0
    sent: int = 0
    bytes_received: int = 0
    bad_crc: int = 0
    garbage: int = 0
    unknown_ids: int = 0
    dropped: int = 0
    handler_errors: int = 0
    send_errors: int = 0
    # Signing on: frames refused by the verify-first verifier (sitl_mock.signing).
    unsigned: int = 0
    mavlink1: int = 0
    bad_signature: int = 0
    replayed: int = 0
    unknown_id_set: set[int] = field(default_factory=set)

    @property
    def signing_rejected(self) -> int:
        return self.unsigned + self.mavlink1 + self.bad_signature + self.replayed

    def as_dict(self) -> dict[str, int]:
        return {
            "received": self.received,
            "sent": self.sent,
            "bytes_received": self.bytes_received,
            "bad_crc": self.bad_crc,
            "garbage": self.garbage,
            "unknown_ids": self.unknown_ids,
            "dropped": self.dropped,
            "handler_errors": self.handler_errors,
            "send_errors": self.send_errors,
            "unsigned": self.unsigned,
            "mavlink1": self.mavlink1,
            "bad_signature": self.bad_signature,
            "replayed": self.replayed,
        }


def new_parser() -> Any:
    """A pymavlink decoder that reports garbage as ``BAD_DATA`` instead of raising."""
    mav = mavlink2.MAVLink(None)
    mav.robust_parsing = True
    return mav


class MavLink:
    """One MAVLink connection; an async context manager (not reentrant)."""

    def __init__(
        self,
        url: str | LinkUrl,
        handler: MessageHandler | None = None,
        *,
        source_system: int = GCS_SYSID,
        source_component: int = GCS_COMPID,
        recorder: FrameRecorder | None = None,
        signing: SigningConfig | None = None,
    ) -> None:
        self.url = url if isinstance(url, LinkUrl) else parse_link_url(url)
        # Signing: outgoing frames signed; incoming ones verified signature-first (never
        # pymavlink's own check, which a forged future timestamp locks out).
        self.signer = Signer(signing) if signing is not None else None
        self.verifier = Verifier(signing) if signing is not None else None
        self.handler = handler
        self.recorder = recorder
        self.stats = LinkStats()
        self._encoder = mavlink2.MAVLink(
            None, srcSystem=source_system, srcComponent=source_component
        )
        self._parsers: dict[Address, Any] = {}
        self._transport: asyncio.BaseTransport | None = None
        self._peers: dict[Address, float] = {}  # address -> last receive (monotonic)
        self._default_peer: Address | None = None
        self._warned_ids: set[int] = set()
        self.local_address: Address | None = None
        self.closed = asyncio.Event()

    # ------------------------------------------------------------------ lifecycle
    async def __aenter__(self) -> MavLink:
        if self._transport is not None:
            raise LinkError(str(self.url), "already open (a MavLink is not reentrant)")
        loop = asyncio.get_running_loop()
        u = self.url
        transport: Any  # a DatagramTransport or a stream Transport, by the URL's kind
        try:
            if u.kind == "udpin":
                transport, _ = await loop.create_datagram_endpoint(
                    lambda: _DatagramProtocol(self), local_addr=(u.host, u.port)
                )
            elif u.kind == "udpout":
                transport, _ = await loop.create_datagram_endpoint(
                    lambda: _DatagramProtocol(self), remote_addr=(u.host, u.port)
                )
                self._default_peer = (u.host, u.port)
            else:
                transport, _ = await loop.create_connection(
                    lambda: _StreamProtocol(self), u.host, u.port
                )
                self._default_peer = (u.host, u.port)
        except OSError as exc:
            raise LinkError(str(u), f"cannot open: {exc.strerror or exc}") from exc
        self._transport = transport
        raw = transport.get_extra_info("socket")
        if raw is not None and u.kind != "tcp":
            # A loaded host that stalls the loop for a moment must not lose the burst of
            # telemetry that arrived meanwhile in a small kernel buffer (Linux caps this
            # at net.core.rmem_max).
            with contextlib.suppress(OSError):
                raw.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, RCVBUF_BYTES)
        sock = transport.get_extra_info("sockname")
        if sock is not None:
            self.local_address = (str(sock[0]), int(sock[1]))
        return self

    async def __aexit__(self, *exc: object) -> None:
        if self._transport is not None:
            self._transport.close()
        self._transport = None
        self.closed.set()

    # ------------------------------------------------------------------ receiving
    def _parser_for(self, addr: Address) -> Any:
        p = self._parsers.get(addr)
        if p is None:
            p = self._parsers[addr] = new_parser()
        return p

    def feed(self, data: bytes, addr: Address, *, datagram: bool) -> None:
        """Decode ``data`` from ``addr`` and dispatch every message (the receive path)."""
        st = self.stats
        st.bytes_received += len(data)
        self._peers[addr] = time.monotonic()
        parser = self._parser_for(addr)
        try:
            msgs = parser.parse_buffer(data) or ()
        except Exception:  # pymavlink raises odd things on odd input: never let it out
            st.garbage += 1
            msgs = ()
            self._parsers.pop(addr, None)  # a parser in an unknown state: start afresh
        if datagram and parser.buf_len() > 0:
            # A frame never spans datagrams: what is left is a truncated frame.
            st.garbage += 1
            parser.buf = bytearray()
            parser.buf_index = 0
            parser.expected_length = mavlink2.HEADER_LEN_V1 + 2
        for msg in msgs:
            mid = msg.get_msgId()
            if mid == mavlink2.MAVLINK_MSG_ID_BAD_DATA:
                if "CRC" in getattr(msg, "reason", ""):
                    st.bad_crc += 1
                else:
                    st.garbage += 1
                continue
            if mid == mavlink2.MAVLINK_MSG_ID_UNKNOWN:
                st.unknown_ids += 1
                if msg.id not in self._warned_ids:
                    self._warned_ids.add(msg.id)
                    log.warning("%s: unknown MAVLink message id %d (ignored)", self.url, msg.id)
                continue
            if self.verifier is not None and not self._signed_ok(msg):
                continue
            st.received += 1
            if self.recorder is not None:
                self.recorder(bytes(msg.get_msgbuf()))
            if self.handler is not None:
                try:
                    self.handler(msg, self, addr)
                except Exception:  # a failing handler must never kill the link
                    st.handler_errors += 1
                    log.exception("%s: handler failed on %s", self.url, msg.get_type())

    def _signed_ok(self, msg: Any) -> bool:
        """Signing on: the frame as received must verify; a refusal is counted by kind."""
        assert self.verifier is not None  # only called with signing on
        verdict = self.verifier.check(msg.get_msgbuf())
        if verdict is Verdict.ACCEPTED:
            return True
        st = self.stats
        if verdict is Verdict.BAD_SIGNATURE:
            st.bad_signature += 1
        elif verdict is Verdict.REPLAYED:
            st.replayed += 1
        elif verdict is Verdict.MAVLINK1:
            st.mavlink1 += 1
        else:
            st.unsigned += 1  # unsigned MAVLink 2, or a malformed signature block
        return False

    # ------------------------------------------------------------------ sending
    @property
    def peers(self) -> list[Address]:
        """Addresses this link can send to (the fixed peer, or everyone heard from)."""
        if self._default_peer is not None:
            return [self._default_peer]
        return list(self._peers)

    def encode(self, msg: Any) -> bytes:
        """Pack ``msg`` with the ground station's identity and the next sequence number."""
        enc = self._encoder
        buf: bytes = self.signer.pack(msg, enc) if self.signer is not None else msg.pack(enc)
        enc.seq = (enc.seq + 1) % 256
        return buf

    def send(self, msg: Any, addr: Address | None = None) -> None:
        """Encode and send ``msg`` to ``addr`` (default: every peer); never blocks."""
        self.send_bytes(self.encode(msg), addr)

    def send_bytes(self, buf: bytes, addr: Address | None = None) -> None:
        transport: Any = self._transport
        if transport is None or transport.is_closing():
            self.stats.send_errors += 1
            return
        targets = [addr] if addr is not None else self.peers
        try:
            if self.url.kind != "tcp":
                for t in targets:
                    if self._default_peer is not None:
                        transport.sendto(buf)
                    else:
                        transport.sendto(buf, t)
            else:
                transport.write(buf)
        except OSError:
            self.stats.send_errors += 1
            return
        self.stats.sent += len(targets) if self.url.kind != "tcp" else 1
        if self.recorder is not None:
            self.recorder(buf)

    @property
    def mav(self) -> Any:
        """The encoder: ``link.mav.heartbeat_encode(...)`` builds messages."""
        return self._encoder


class _DatagramProtocol(asyncio.DatagramProtocol):
    def __init__(self, link: MavLink) -> None:
        self.link = link

    def datagram_received(self, data: bytes, addr: tuple[Any, ...]) -> None:
        self.link.feed(data, (str(addr[0]), int(addr[1])), datagram=True)

    def error_received(self, exc: Exception) -> None:
        # ICMP port unreachable from a vehicle that went away: count, keep listening.
        self.link.stats.send_errors += 1

    def connection_lost(self, exc: Exception | None) -> None:
        self.link.closed.set()


class _StreamProtocol(asyncio.Protocol):
    def __init__(self, link: MavLink) -> None:
        self.link = link

    def data_received(self, data: bytes) -> None:
        peer = self.link._default_peer or ("tcp", 0)
        self.link.feed(data, peer, datagram=False)

    def connection_lost(self, exc: Exception | None) -> None:
        self.link.closed.set()
