"""Share the fleet with another ground station: ``--forward udp:HOST:PORT``, as mavlink-router.

Every frame the bridge's links accept from the vehicles (CRC checked, signature verified
when signing is on) is relayed to each forward target, and every frame a target sends
back is relayed to the vehicles. Frames travel as they came, byte for byte (never decoded
and encoded again), so a signed frame keeps its signature, its link id and its timestamp,
and the other end verifies it exactly as if it were on the vehicle's own link.

Routing is mavlink-router's (``Endpoint::accept_msg``): each side learns the
(system, component) ids it hears; a frame with no target (HEARTBEAT, telemetry) or target
system 0 goes everywhere but back where it came from; a frame for a system (and
component) goes only where that system was heard. So a QGroundControl on the forward
port sees every vehicle's heartbeat and position and the replies to its own commands,
but not the COMMAND_ACKs meant for the bridge (unless it shares the bridge's ids: give it
another system id), and its COMMAND_LONG to system 2 reaches system 2 only. Frames from
one forward target also reach the others, as between mavlink-router's endpoints.

The bridge stays the one that flies: nothing the other ground station sends is blocked,
and a mode change it sends is what a pilot's switch is. When the vehicle takes it, its
heartbeat says so and the engagement releases it (``swarmctl.engagement``: no more
setpoints, out of the team, never switched back), exactly as for a pilot on the radio.
The forwarder only reports the request (``on_mode_request``) for the event log: a request
the vehicle refuses (an unsigned one with signing on, say) releases nothing.

A forward target is a UDP peer at a fixed address (mavlink-router's ``-e HOST:PORT``,
QGroundControl's and MAVProxy's default ``udpin`` on 14550): its socket is connected to
that address, so only datagrams from it are taken.
"""

from __future__ import annotations

import asyncio
import ipaddress
import logging
import re
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any, cast

from swarmctl.errors import ForwardUrlError, LinkError
from swarmctl.link import GCS_COMPID, GCS_SYSID, Address, MavLink, mavlink2, new_parser
from swarmctl.mavtypes import CommandLong, MavMessage, SetMode

__all__ = [
    "ForwardStats",
    "ForwardUrl",
    "Forwarder",
    "ModeRequestListener",
    "parse_forward_url",
    "parse_forward_urls",
]

log = logging.getLogger(__name__)

_URL = re.compile(r"^udp:(\[[^\]]*\]|[^:\[\]]*):([^:]*)$")
_LABEL = r"[A-Za-z0-9]([A-Za-z0-9-]{0,61}[A-Za-z0-9])?"
_HOSTNAME = re.compile(rf"^(?=.{{1,253}}$){_LABEL}(\.{_LABEL})*$")
_EXPECTED = (
    "expected udp:HOST:PORT, where the other ground station listens "
    "(e.g. udp:127.0.0.1:14550 for QGroundControl or MAVProxy)"
)
# Commands that change a vehicle's mode: what a pilot's GCS sends to take a vehicle.
MODE_COMMANDS = {
    mavlink2.MAV_CMD_DO_SET_MODE: "DO_SET_MODE",
    mavlink2.MAV_CMD_NAV_RETURN_TO_LAUNCH: "NAV_RETURN_TO_LAUNCH",
    mavlink2.MAV_CMD_NAV_LAND: "NAV_LAND",
}

#: ``listener(target_sysid, text)``: a forward target asked a vehicle (0: every vehicle)
#: for another mode; ``text`` says who and how.
ModeRequestListener = Callable[[int, str], None]


@dataclass(frozen=True)
class ForwardUrl:
    """Where another ground station listens for MAVLink over UDP."""

    host: str
    port: int

    def __str__(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"udp:{host}:{self.port}"


def parse_forward_url(text: str) -> ForwardUrl:
    """``udp:127.0.0.1:14550`` -> ForwardUrl; anything else is a :class:`ForwardUrlError`."""
    if not isinstance(text, str):
        raise ForwardUrlError(repr(text), f"not a string; {_EXPECTED}")
    url = text.strip()
    scheme = url.split(":", 1)[0]
    if scheme in ("udpin", "udpout", "tcp", "serial") and url != scheme:
        raise ForwardUrlError(
            text,
            f"{scheme}: is not a forward target; only udp:HOST:PORT is (the bridge sends "
            "to the other ground station, which answers to where it heard from)",
        )
    m = _URL.match(url)
    if m is None:
        raise ForwardUrlError(text, _EXPECTED)
    host, port_text = m.groups()
    host = host[1:-1] if host.startswith("[") else host
    if not host:
        raise ForwardUrlError(text, f"no host; {_EXPECTED}")
    try:
        ipaddress.ip_address(host)
    except ValueError:
        if not _HOSTNAME.match(host):
            why = f"{host!r} is neither an IP address nor a host name"
            raise ForwardUrlError(text, why) from None
    if re.fullmatch(r"[0-9]{1,5}", port_text) is None:
        raise ForwardUrlError(text, f"port {port_text!r} is not a number; {_EXPECTED}")
    port = int(port_text)
    if not 1 <= port <= 65535:
        raise ForwardUrlError(text, f"port {port} is out of range 1..65535")
    return ForwardUrl(host, port)


def parse_forward_urls(texts: Iterable[str | ForwardUrl]) -> list[ForwardUrl]:
    """Each parsed; the same target twice is refused (it would get every frame twice)."""
    out: list[ForwardUrl] = []
    for t in texts:
        u = t if isinstance(t, ForwardUrl) else parse_forward_url(t)
        if u in out:
            raise ForwardUrlError(str(t), "this target is given twice")
        out.append(u)
    return out


@dataclass
class ForwardStats:
    """Counters of one forward target (frames, not datagrams)."""

    to_gcs: int = 0  # vehicle frames relayed to it
    filtered: int = 0  # vehicle frames for another system (not relayed to it)
    from_gcs: int = 0  # frames it sent us
    to_vehicles: int = 0  # of those, relayed to a vehicle link (once per link)
    unroutable: int = 0  # for a system nobody has been heard from
    garbage: int = 0  # bytes that are no MAVLink frame, bad CRCs included
    send_errors: int = 0  # sends that failed (nobody listening there: ICMP port unreachable)
    mode_requests: int = 0  # SET_MODE, DO_SET_MODE, RTL, LAND among what it sent
    seen: set[tuple[int, int]] = field(default_factory=set)  # (sysid, compid) heard from it

    def as_dict(self) -> dict[str, Any]:
        return {
            "to_gcs": self.to_gcs,
            "filtered": self.filtered,
            "from_gcs": self.from_gcs,
            "to_vehicles": self.to_vehicles,
            "unroutable": self.unroutable,
            "garbage": self.garbage,
            "send_errors": self.send_errors,
            "mode_requests": self.mode_requests,
            "systems": [f"{s}/{c}" for s, c in sorted(self.seen)],
        }


def _target(msg: MavMessage) -> tuple[int, int]:
    """(target system, target component) of a message; 0 where it has none (broadcast)."""
    return int(getattr(msg, "target_system", 0) or 0), int(getattr(msg, "target_component", 0) or 0)


def _accepts(seen: set[tuple[int, int]], src: tuple[int, int], target: tuple[int, int]) -> bool:
    """mavlink-router's rule: never back to its source; broadcast to all; else to where the
    target (system and component, or the system when the component is 0) was heard."""
    if src in seen:
        return False
    sysid, compid = target
    if sysid == 0:
        return True
    if compid > 0:
        return (sysid, compid) in seen
    return any(s == sysid for s, _ in seen)


class _Target(asyncio.DatagramProtocol):
    """The socket towards one forward target."""

    def __init__(self, fwd: Forwarder, url: ForwardUrl) -> None:
        self.fwd = fwd
        self.url = url
        self.stats = ForwardStats()
        self.transport: asyncio.DatagramTransport | None = None
        self._parser = new_parser()

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = transport  # type: ignore[assignment]

    def datagram_received(self, data: bytes, addr: tuple[Any, ...]) -> None:
        self.fwd._from_target(self, data)

    def error_received(self, exc: Exception) -> None:
        self.stats.send_errors += 1  # nobody listens there (yet): keep relaying

    def send(self, buf: bytes) -> None:
        t = self.transport
        if t is None or t.is_closing():
            self.stats.send_errors += 1
            return
        try:
            t.sendto(buf)
        except OSError:
            self.stats.send_errors += 1
            return
        self.stats.to_gcs += 1

    def parse(self, data: bytes) -> list[Any]:
        """Whole frames of one datagram (a frame never spans datagrams)."""
        p = self._parser
        try:
            msgs = list(p.parse_buffer(data) or ())
        except Exception:  # pymavlink raises odd things on odd input
            self.stats.garbage += 1
            self._parser = new_parser()
            return []
        if p.buf_len() > 0:
            self.stats.garbage += 1  # a truncated frame: start the next datagram afresh
            self._parser = new_parser()
        out = []
        for msg in msgs:
            if msg.get_msgId() == mavlink2.MAVLINK_MSG_ID_BAD_DATA:
                self.stats.garbage += 1
            else:
                out.append(msg)
        return out


class Forwarder:
    """Relays the frames of ``links`` to and from each forward target; an async context
    manager (not reentrant): opens the targets' sockets and hooks the links on enter."""

    def __init__(
        self,
        urls: Sequence[str | ForwardUrl],
        links: Sequence[MavLink],
        *,
        identity: tuple[int, int] = (GCS_SYSID, GCS_COMPID),
        on_mode_request: ModeRequestListener | None = None,
    ) -> None:
        """``identity``: the bridge's own (system, component) ids, to warn about a forward
        target that uses them too (its acks and signing stream would mix with ours)."""
        self.urls = parse_forward_urls(urls)
        self.links = list(links)
        self.identity = identity
        self.on_mode_request = on_mode_request
        self.targets: list[_Target] = []
        # Vehicle side, learned from what the links accept: system id -> where it was heard.
        self._routes: dict[int, tuple[MavLink, Address]] = {}
        self._warned: set[tuple[str, str]] = set()
        self._open = False

    # ------------------------------------------------------------------ lifecycle
    async def __aenter__(self) -> Forwarder:
        if self._open or self.targets:
            raise RuntimeError("a Forwarder is not reentrant")
        loop = asyncio.get_running_loop()
        try:
            for url in self.urls:
                target = _Target(self, url)
                try:
                    # A connected socket: the kernel takes datagrams from the target only
                    # (asyncio leaves a socket with allow_broadcast unconnected, so no
                    # broadcast targets: anyone could talk to the vehicles through it).
                    await loop.create_datagram_endpoint(
                        lambda t=target: t,  # type: ignore[misc]
                        remote_addr=(url.host, url.port),
                    )
                except OSError as exc:
                    why = f"cannot open forward: {exc.strerror or exc}"
                    raise LinkError(str(url), why) from exc
                self.targets.append(target)
        except BaseException:
            self._close_targets()
            raise
        for link in self.links:
            link.frame_listeners.append(self._from_vehicle)
        self._open = True
        for url in self.urls:
            log.info("forwarding every vehicle's MAVLink to %s and back", url)
        return self

    async def __aexit__(self, *exc: object) -> None:
        for link in self.links:
            if self._from_vehicle in link.frame_listeners:
                link.frame_listeners.remove(self._from_vehicle)
        self._close_targets()
        self._open = False

    def _close_targets(self) -> None:
        for t in self.targets:
            if t.transport is not None:
                t.transport.close()

    def stats(self) -> dict[str, dict[str, Any]]:
        return {str(t.url): t.stats.as_dict() for t in self.targets}

    def _warn_once(self, key: tuple[str, str], text: str, *args: object) -> None:
        if key not in self._warned:
            self._warned.add(key)
            log.warning(text, *args)

    # ------------------------------------------------------------------ vehicles -> targets
    def _from_vehicle(self, msg: MavMessage, link: MavLink, addr: Address) -> None:
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        self._routes[src[0]] = (link, addr)
        target = _target(msg)
        buf = bytes(msg.get_msgbuf())
        for t in self.targets:
            if _accepts(t.stats.seen, src, target):
                t.send(buf)
            else:
                t.stats.filtered += 1

    # ------------------------------------------------------------------ targets -> vehicles
    def _from_target(self, origin: _Target, data: bytes) -> None:
        for msg in origin.parse(data):
            st = origin.stats
            st.from_gcs += 1
            src = (msg.get_srcSystem(), msg.get_srcComponent())
            if src not in st.seen:
                st.seen.add(src)
                if src == self.identity:
                    self._warn_once(
                        (str(origin.url), "identity"),
                        "%s uses the bridge's own system/component id %d/%d: give it another "
                        "system id, or its acks and signing stream mix with the bridge's",
                        origin.url,
                        *src,
                    )
            target = _target(msg)
            self._note_mode_request(origin, msg, target[0])
            buf = bytes(msg.get_msgbuf())
            self._to_vehicles(origin, buf, target[0])
            for other in self.targets:
                if other is not origin and _accepts(other.stats.seen, src, target):
                    other.send(buf)

    def _to_vehicles(self, origin: _Target, buf: bytes, sysid: int) -> None:
        st = origin.stats
        if sysid == 0:
            for link in self.links:  # broadcast: every vehicle of every link
                link.send_bytes(buf)
                st.to_vehicles += 1
            return
        route = self._routes.get(sysid)
        if route is None:
            elsewhere = any(s == sysid for t in self.targets for s, _ in t.stats.seen)
            if not elsewhere:  # not another forward target's system either
                st.unroutable += 1
                self._warn_once(
                    (str(origin.url), f"sysid {sysid}"),
                    "%s sent a frame for system %d, which no link has heard from: dropped",
                    origin.url,
                    sysid,
                )
            return
        link, addr = route
        link.send_bytes(buf, addr)
        st.to_vehicles += 1

    def _note_mode_request(self, origin: _Target, msg: MavMessage, sysid: int) -> None:
        mtype = msg.get_type()
        if mtype == "SET_MODE":
            what = f"SET_MODE custom mode {cast(SetMode, msg).custom_mode}"
        elif mtype in ("COMMAND_LONG", "COMMAND_INT"):
            cmd = cast(CommandLong, msg)
            if cmd.command not in MODE_COMMANDS:
                return
            what = MODE_COMMANDS[cmd.command]
            if cmd.command == mavlink2.MAV_CMD_DO_SET_MODE:
                what += f" ({cmd.param1:g}, {cmd.param2:g}, {cmd.param3:g})"
        else:
            return
        origin.stats.mode_requests += 1
        who = f"system {sysid}" if sysid else "every vehicle"
        text = f"{origin.url} asks {who} for a mode change ({what}): a pilot taking over"
        log.warning("%s", text)
        if self.on_mode_request is not None:
            try:
                self.on_mode_request(sysid, text)
            except Exception:  # a failing listener must never stop the relay
                log.exception("forward: mode-request listener failed")
