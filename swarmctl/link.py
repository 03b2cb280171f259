"""The asyncio MAVLink link layer: pymavlink's generated dialect on asyncio endpoints.

One :class:`MavLink` per connection URL, written as mavutil writes them:

- ``udpin:HOST:PORT`` (also ``udp:``): listen; replies go to whoever sent to us, and each
  vehicle is answered at the address its heartbeats come from;
- ``udpout:HOST:PORT``: send to a fixed peer (the PX4 API-link layout, 14540 + i);
- ``tcp:HOST:PORT``: a stream connection. It reconnects by itself (as mavutil's
  ``autoreconnect`` does, but with bounded exponential backoff and jitter, see
  :class:`Reconnect`): a refused connection at open is retried ``start_attempts`` times
  before :class:`~swarmctl.errors.LinkError`; a connection that drops later (the peer
  closed it, a reset) is retried until :meth:`MavLink.close`. Every drop, failed attempt
  and reconnection is counted in :class:`LinkStats`, logged and passed to the link's
  ``listeners`` as a :class:`LinkEvent`. Bytes of a frame cut off by the drop are
  discarded with the old connection's parser; sends while disconnected are dropped and
  counted in ``send_errors`` (a setpoint stream must never queue up stale setpoints).

No thread per vehicle and no blocking call: frames are decoded in the endpoint's
``datagram_received`` / ``data_received`` callbacks with pymavlink's ``parse_buffer`` (a
datagram of whole, valid MAVLink 2 frames with :mod:`swarmctl.fast_decode`: the same
messages, fewer microseconds) and handed to one synchronous ``handler(msg, link, addr)``.
A failing handler is logged and counted; it never kills the loop. Encoding uses one
``MAVLink`` object carrying the ground station's identity (system 255, component 190 by
default), MAVLink 2 only.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import os
import random
import socket
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Literal

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from swarmcore.clock import DatagramTally
from swarmcore.signing import Signer, SigningConfig, Verdict, Verifier
from swarmctl.errors import LinkError
from swarmctl.fast_decode import DecodeError, decode_datagram
from swarmctl.fast_encode import AttitudeTargetEncoder
from swarmctl.link_url import DEFAULT_RECONNECT, LinkUrl, Reconnect, parse_link_url
from swarmctl.mavtypes import MavMessage

__all__ = [
    "DEFAULT_RECONNECT",
    "Address",
    "LinkEvent",
    "LinkListener",
    "LinkStats",
    "LinkUrl",
    "MavLink",
    "MessageHandler",
    "Reconnect",
    "mavlink2",
    "parse_link_url",
]

log = logging.getLogger(__name__)

Address = tuple[str, int]
#: ``handler(msg, link, addr)``: called on the event loop for every decoded message.
MessageHandler = Callable[[MavMessage, "MavLink", Address], None]
#: ``recorder(raw_frame)``: every frame received or sent, for the .tlog.
FrameRecorder = Callable[[bytes], None]
#: ``listener(msg, link, addr)``: each accepted frame; ``msg.get_msgbuf()`` is it as received.
FrameListener = Callable[[MavMessage, "MavLink", Address], None]

GCS_SYSID = 255
GCS_COMPID = 190  # MAV_COMP_ID_MISSIONPLANNER: what ground stations use
RCVBUF_BYTES = 4 << 20


@dataclass(frozen=True)
class LinkEvent:
    """What happened to a stream connection: ``disconnected`` (``reason`` says why),
    ``connect-failed`` (an attempt failed; ``retry_in_s`` until the next one) or
    ``connected`` (``attempt`` 1 at open; a reconnection after a drop has ``reconnect``)."""

    url: str
    kind: Literal["connected", "disconnected", "connect-failed"]
    text: str
    attempt: int = 0
    retry_in_s: float | None = None
    reconnect: bool = False


#: ``listener(event)``: called on the event loop for every :class:`LinkEvent`.
LinkListener = Callable[[LinkEvent], None]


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
    # tcp: connections that dropped, failed connection attempts, reconnections made.
    disconnects: int = 0
    connect_failures: int = 0
    reconnects: int = 0
    # Signing on: frames refused by the verify-first verifier (swarmcore.signing).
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
            "disconnects": self.disconnects,
            "connect_failures": self.connect_failures,
            "reconnects": self.reconnects,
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

    #: datagrams of whole, valid MAVLink 2 frames through :mod:`swarmctl.fast_decode`
    #: (False: every datagram through pymavlink's parser, the benches' baseline)
    fast_decode = True

    def __init__(
        self,
        url: str | LinkUrl,
        handler: MessageHandler | None = None,
        *,
        source_system: int = GCS_SYSID,
        source_component: int = GCS_COMPID,
        recorder: FrameRecorder | None = None,
        signing: SigningConfig | None = None,
        reconnect: Reconnect | None = DEFAULT_RECONNECT,
    ) -> None:
        """``reconnect``: the backoff of a ``tcp`` link (None: one attempt at open, and a
        dropped connection closes the link for good); ignored by UDP links."""
        self.url = url if isinstance(url, LinkUrl) else parse_link_url(url)
        self.reconnect = reconnect
        self.listeners: list[LinkListener] = []
        self.frame_listeners: list[FrameListener] = []  # raw frames out (swarmctl.forward)
        self._rng = random.Random()
        self._retry = 0  # tcp: failed attempts in a row since the last frame-bearing connection
        self._closing = False
        self._reconnect_task: asyncio.Task[None] | None = None
        # Signing: outgoing frames signed; incoming ones verified signature-first (never
        # pymavlink's own check, which a forged future timestamp locks out).
        self.signer = Signer(signing) if signing is not None else None
        self.verifier = Verifier(signing) if signing is not None else None
        self.handler = handler
        self.recorder = recorder
        #: the lockstep clock's count of datagrams in flight (None: real time)
        self.tally: DatagramTally | None = None
        self.stats = LinkStats()
        self._encoder = mavlink2.MAVLink(
            None, srcSystem=source_system, srcComponent=source_component
        )
        #: SET_ATTITUDE_TARGET packed fast, on this encoder's sequence and signer
        self.attitude_target = AttitudeTargetEncoder(self._encoder, self.signer)
        self._parsers: dict[Address, Any] = {}
        self._transport: asyncio.BaseTransport | None = None
        self._protocol: _StreamProtocol | None = None
        self._peers: dict[Address, float] = {}  # address -> last receive (monotonic)
        self._default_peer: Address | None = None
        self._warned_ids: set[str] = set()
        self.local_address: Address | None = None
        self.closed = asyncio.Event()

    # ------------------------------------------------------------------ lifecycle
    async def __aenter__(self) -> MavLink:
        if self._transport is not None or self._closing:
            raise LinkError(str(self.url), "already open (a MavLink is not reentrant)")
        loop = asyncio.get_running_loop()
        u = self.url
        transport: Any  # a DatagramTransport or a stream Transport, by the URL's kind
        if u.kind == "tcp":
            self._default_peer = (u.host, u.port)
            await self._open_tcp()
            return self
        try:
            if u.kind == "udpin":
                transport, _ = await loop.create_datagram_endpoint(
                    lambda: _DatagramProtocol(self), local_addr=(u.host, u.port)
                )
            else:
                transport, _ = await loop.create_datagram_endpoint(
                    lambda: _DatagramProtocol(self), remote_addr=(u.host, u.port)
                )
                self._default_peer = (u.host, u.port)
        except OSError as exc:
            raise LinkError(str(u), f"cannot open: {exc.strerror or exc}") from exc
        self._transport = transport
        raw = transport.get_extra_info("socket")
        if raw is not None:
            # A loaded host that stalls the loop for a moment must not lose the burst of
            # telemetry that arrived meanwhile in a small kernel buffer (Linux caps this
            # at net.core.rmem_max).
            with contextlib.suppress(OSError):
                raw.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, RCVBUF_BYTES)
        self._set_local(transport)
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close()

    async def close(self) -> None:
        """Close the link for good: no more reconnection attempts (also mid-backoff)."""
        self._closing = True
        task, self._reconnect_task = self._reconnect_task, None
        if task is not None and task is not asyncio.current_task():
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await task
        if self._transport is not None:
            self._transport.close()
        self._transport = None
        self.closed.set()

    @property
    def connected(self) -> bool:
        """A transport is up (UDP: open; tcp: connected, not between reconnections)."""
        return self._transport is not None and not self._transport.is_closing()

    def _set_local(self, transport: asyncio.BaseTransport) -> None:
        sock = transport.get_extra_info("sockname")
        if sock is not None:
            self.local_address = (str(sock[0]), int(sock[1]))

    # ------------------------------------------------------------------ tcp connection
    def _notify(self, event: LinkEvent) -> None:
        for listener in list(self.listeners):
            try:
                listener(event)
            except Exception:  # a failing listener must never stop the reconnection
                log.exception("%s: link listener failed on %s", self.url, event.kind)

    async def _connect_tcp(self) -> None:
        """One connection attempt; OSError or TimeoutError when it fails."""
        loop = asyncio.get_running_loop()
        u = self.url
        timeout_s = self.reconnect.connect_timeout_s if self.reconnect is not None else None
        async with asyncio.timeout(timeout_s):
            transport, protocol = await loop.create_connection(
                lambda: _StreamProtocol(self), u.host, u.port
            )
        if self._closing:  # closed while the attempt was in flight
            transport.close()
            raise ConnectionAbortedError("link closed")
        if transport.is_closing() or self._protocol is not protocol:
            # Dropped between connection_made and here: an attempt that failed.
            transport.close()
            raise ConnectionResetError("connection dropped at once")
        protocol.established = True
        raw = transport.get_extra_info("socket")
        if raw is not None:
            with contextlib.suppress(OSError):
                raw.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self._set_local(transport)

    @staticmethod
    def _why(exc: BaseException) -> str:
        if isinstance(exc, TimeoutError):
            return "connection attempt timed out"
        if isinstance(exc, OSError):
            # asyncio words a refusal "Connect call failed (addr)": say what the errno says.
            return os.strerror(exc.errno) if exc.errno else str(exc.strerror or exc)
        return str(exc) or type(exc).__name__

    def _failed_attempt(self, exc: BaseException, attempt: int, retry_in_s: float | None) -> None:
        self.stats.connect_failures += 1
        why = self._why(exc)
        text = f"connection attempt {attempt} failed ({why})" + (
            f"; next in {retry_in_s:.2f} s" if retry_in_s is not None else ""
        )
        log.warning("%s: %s", self.url, text)
        self._notify(LinkEvent(str(self.url), "connect-failed", text, attempt, retry_in_s))

    async def _open_tcp(self) -> None:
        """Connect at open: ``start_attempts`` tries with backoff, then LinkError."""
        policy = self.reconnect
        attempts = policy.start_attempts if policy is not None else 1
        for attempt in range(1, attempts + 1):
            try:
                await self._connect_tcp()
            except (OSError, TimeoutError) as exc:
                last = attempt == attempts
                self._retry += 1
                delay = None if last or policy is None else policy.delay_s(self._retry, self._rng)
                self._failed_attempt(exc, attempt, delay)
                if last:
                    tries = f" after {attempts} attempts" if attempts > 1 else ""
                    raise LinkError(str(self.url), f"cannot open: {self._why(exc)}{tries}") from exc
                assert delay is not None  # not the last attempt, so policy is set
                await asyncio.sleep(delay)
                continue
            text = f"connected to {self.url.host}:{self.url.port}"
            log.info("%s: %s", self.url, text)
            self._notify(LinkEvent(str(self.url), "connected", text, attempt))
            return

    def _connection_lost(self, protocol: _StreamProtocol, exc: Exception | None) -> None:
        if protocol is not self._protocol:
            return  # a late callback of a connection already replaced
        self._transport = None
        self._protocol = None
        # A frame cut off by the drop must not be completed by the next connection's bytes.
        self._parsers.clear()
        if not protocol.established:
            return  # lost during the attempt: _connect_tcp reports it as a failed attempt
        if self._closing:
            self.closed.set()
            return
        self.stats.disconnects += 1
        reason = f"connection lost ({self._why(exc)})" if exc is not None else "peer closed"
        if self.reconnect is None:
            log.warning("%s: %s; reconnection is off: link closed", self.url, reason)
            self._notify(LinkEvent(str(self.url), "disconnected", reason))
            self.closed.set()
            return
        log.warning("%s: %s; reconnecting", self.url, reason)
        self._notify(LinkEvent(str(self.url), "disconnected", reason))
        self._reconnect_task = asyncio.get_running_loop().create_task(
            self._reconnect_loop(), name=f"reconnect {self.url}"
        )

    async def _reconnect_loop(self) -> None:
        """After a drop: retry with backoff until connected or closed."""
        policy = self.reconnect
        assert policy is not None  # only started with reconnection on
        attempt = 0
        while not self._closing:
            self._retry += 1
            await asyncio.sleep(policy.delay_s(self._retry, self._rng))
            attempt += 1
            try:
                await self._connect_tcp()
            except (OSError, TimeoutError) as exc:
                self._failed_attempt(exc, attempt, policy.delay_s(self._retry + 1, self._rng))
                continue
            self.stats.reconnects += 1
            text = f"reconnected to {self.url.host}:{self.url.port} (attempt {attempt})"
            log.warning("%s: %s", self.url, text)
            self._notify(LinkEvent(str(self.url), "connected", text, attempt, reconnect=True))
            break
        self._reconnect_task = None

    # ------------------------------------------------------------------ receiving
    def _parser_for(self, addr: Address) -> Any:
        p = self._parsers.get(addr)
        if p is None:
            p = self._parsers[addr] = new_parser()
        return p

    def _parse(self, data: bytes, addr: Address, datagram: bool) -> Any:
        """pymavlink's robust parser on ``data``: its messages, BAD_DATA included."""
        st = self.stats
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
        return msgs

    def feed(self, data: bytes, addr: Address, *, datagram: bool) -> None:
        """Decode ``data`` from ``addr`` and dispatch every message (the receive path)."""
        st = self.stats
        st.bytes_received += len(data)
        self._peers[addr] = time.monotonic()
        msgs: Any = None
        if datagram and self.fast_decode:
            # Whole, valid MAVLink 2 frames (all a healthy link carries) without
            # pymavlink's parser; anything else goes to it below and is counted there.
            with contextlib.suppress(DecodeError):
                msgs = decode_datagram(data)
        if msgs is None:
            msgs = self._parse(data, addr, datagram)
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
                # pymavlink's MAVLink_unknown keeps the id only in its name, UNKNOWN_<id>
                # (its ``id`` is the class's 0).
                unknown_id = msg.get_type().removeprefix("UNKNOWN_")
                if unknown_id not in self._warned_ids:
                    self._warned_ids.add(unknown_id)
                    log.warning("%s: unknown MAVLink message id %s (ignored)", self.url, unknown_id)
                continue
            if self.verifier is not None and not self._signed_ok(msg):
                continue
            st.received += 1
            self._retry = 0  # a connection that carries MAVLink: the backoff starts afresh
            if self.recorder is not None:
                self.recorder(bytes(msg.get_msgbuf()))
            for frame_listener in self.frame_listeners:
                try:
                    frame_listener(msg, self, addr)
                except Exception:  # a failing listener must never kill the link either
                    st.handler_errors += 1
                    log.exception("%s: frame listener failed on %s", self.url, msg.get_type())
            if self.handler is not None:
                try:
                    self.handler(msg, self, addr)
                except Exception:  # a failing handler must never kill the link
                    st.handler_errors += 1
                    log.exception("%s: handler failed on %s", self.url, msg.get_type())

    def _signed_ok(self, msg: MavMessage) -> bool:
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

    def encode(self, msg: MavMessage) -> bytes:
        """Pack ``msg`` with the ground station's identity and the next sequence number."""
        enc = self._encoder
        buf: bytes = self.signer.pack(msg, enc) if self.signer is not None else msg.pack(enc)
        enc.seq = (enc.seq + 1) % 256
        return buf

    def send(self, msg: MavMessage, addr: Address | None = None) -> None:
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
                tally = self.tally
                for t in targets:
                    if self._default_peer is not None:
                        transport.sendto(buf)
                    else:
                        transport.sendto(buf, t)
                    if tally is not None:
                        tally.sent(t)
            else:
                transport.write(buf)
        except OSError:
            self.stats.send_errors += 1
            return
        self.stats.sent += len(targets) if self.url.kind != "tcp" else 1
        if self.recorder is not None:
            self.recorder(buf)

    def send_frames(self, frames: list[tuple[bytes, Address]]) -> None:
        """Send encoded frames, each to its address, as :meth:`send_bytes` would one by
        one (the controller's tick: one call per link, not one per pursuer)."""
        transport: Any = self._transport
        if self.url.kind == "tcp":
            for buf, addr in frames:
                self.send_bytes(buf, addr)
            return
        st = self.stats
        if transport is None or transport.is_closing():
            st.send_errors += len(frames)
            return
        tally, recorder, fixed = self.tally, self.recorder, self._default_peer is not None
        for buf, addr in frames:
            try:
                if fixed:
                    transport.sendto(buf)
                else:
                    transport.sendto(buf, addr)
            except OSError:
                st.send_errors += 1
                continue
            if tally is not None:
                tally.sent(addr)
            st.sent += 1
            if recorder is not None:
                recorder(buf)

    @property
    def mav(self) -> Any:
        """The encoder: ``link.mav.heartbeat_encode(...)`` builds messages."""
        return self._encoder


class _DatagramProtocol(asyncio.DatagramProtocol):
    def __init__(self, link: MavLink) -> None:
        self.link = link

    def datagram_received(self, data: bytes, addr: tuple[Any, ...]) -> None:
        source = (str(addr[0]), int(addr[1]))
        tally = self.link.tally
        if tally is not None:
            tally.received(source)
        self.link.feed(data, source, datagram=True)

    def error_received(self, exc: Exception) -> None:
        # ICMP port unreachable from a vehicle that went away: count, keep listening.
        self.link.stats.send_errors += 1

    def connection_lost(self, exc: Exception | None) -> None:
        self.link.closed.set()


class _StreamProtocol(asyncio.Protocol):
    """One tcp connection of a link; the link reads only from its current one."""

    def __init__(self, link: MavLink) -> None:
        self.link = link
        self.established = False  # set once the connection attempt has succeeded

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        # Current from its first byte: data may arrive before create_connection returns.
        self.link._protocol = self
        self.link._transport = transport

    def data_received(self, data: bytes) -> None:
        link = self.link
        if self is not link._protocol:
            return  # bytes of a replaced connection: never mixed into the new one
        link.feed(data, link._default_peer or ("tcp", 0), datagram=False)

    def connection_lost(self, exc: Exception | None) -> None:
        self.link._connection_lost(self, exc)
