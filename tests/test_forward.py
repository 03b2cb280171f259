"""``--forward``: another ground station shares the fleet, as through mavlink-router.

The other GCS is a real pymavlink client (``mavutil`` ``udpin`` on a free loopback port,
where QGroundControl listens), system 250; the vehicles are the embedded mock SITL or,
for the routing rules, raw UDP sockets sending frames we build. Every wait is a
condition wait with a generous wall-clock bound.
"""

from __future__ import annotations

import asyncio
import os
import socket
import time
from collections.abc import Callable
from typing import Any

import pytest
import torch

os.environ.setdefault("MAVLINK20", "1")

from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mavlink2
from sitl_helpers import free_udp_port

from policy.registry import resolve_policy
from swarmcore.scenario import load_scenario
from swarmcore.signing import SigningConfig, Verdict, Verifier
from swarmctl.embedded import fly_embedded
from swarmctl.engagement import EngagementConfig
from swarmctl.errors import ForwardUrlError
from swarmctl.forward import Forwarder, ForwardUrl, parse_forward_url, parse_forward_urls
from swarmctl.link import MavLink
from swarmctl.protocol import CommandPolicy

torch.set_num_threads(1)
SPEEDUP = 1.0
# A loaded host stalls the loop for a while: generous waits for discovery and acks.
PATIENT = EngagementConfig(
    discover_timeout_s=10.0, position_timeout_s=10.0, commands=CommandPolicy(timeout_s=3.0)
)
WAIT_S = 60.0  # wall bound of every condition wait (a loaded host is slow, never wrong)
KEY = bytes(range(32))
CLIENT_SYSID = 250
PX4_RTL = (1, 4, 5)  # DO_SET_MODE: custom mode, AUTO, RTL


class OtherGcs:
    """A pymavlink ground station listening where ``--forward`` sends (QGC's place)."""

    def __init__(self, key: bytes | None = None) -> None:
        self.port = free_udp_port()
        self.conn = mavutil.mavlink_connection(
            f"udpin:127.0.0.1:{self.port}", source_system=CLIENT_SYSID, source_component=190
        )
        self.conn.port.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
        if key is not None:
            self.conn.setup_signing(key, sign_outgoing=True)
        self.received: list[Any] = []
        self._pump: asyncio.Task[None] | None = None

    @property
    def url(self) -> str:
        return f"udp:127.0.0.1:{self.port}"

    def start(self) -> None:
        self._pump = asyncio.get_running_loop().create_task(self._run())

    async def _run(self) -> None:
        while True:
            msg = self.conn.recv_match(blocking=False)
            if msg is None:
                await asyncio.sleep(0.002)
            elif msg.get_type() != "BAD_DATA":
                self.received.append(msg)

    async def wait_for(self, pred: Callable[[], bool], what: str) -> None:
        deadline = time.monotonic() + WAIT_S
        while not pred():
            if time.monotonic() > deadline:
                raise AssertionError(f"the other GCS never saw {what}")
            await asyncio.sleep(0.01)

    def command(self, sysid: int, command: int, *params: float) -> None:
        p = [float(x) for x in params] + [0.0] * (7 - len(params))
        self.conn.mav.command_long_send(sysid, 1, command, 0, *p)

    def ack(self, sysid: int, command: int, since: int = 0) -> Any | None:
        for m in self.received[since:]:
            mine = m.get_type() == "COMMAND_ACK" and m.get_srcSystem() == sysid
            if mine and m.command == command:
                return m
        return None

    async def close(self) -> None:
        if self._pump is not None:
            self._pump.cancel()
            with pytest.raises(asyncio.CancelledError):
                await self._pump
        self.conn.close()


def _seen_all(gcs: OtherGcs, since: int, sysids: list[int]) -> Callable[[], bool]:
    """Every system's heartbeat and GLOBAL_POSITION_INT after ``since``."""

    def pred() -> bool:
        got = {(m.get_srcSystem(), m.get_type()) for m in gcs.received[since:]}
        return all((s, t) in got for s in sysids for t in ("HEARTBEAT", "GLOBAL_POSITION_INT"))

    return pred


async def _fly_with(gcs: OtherGcs, script: Callable[[Any, Any], Any], **kw: Any) -> Any:
    """An embedded 3v1-fan engagement forwarded to ``gcs``; ``script(bridge, sitl)`` runs
    beside it and must end it (by taking two of its three pursuers); its failure fails."""
    sc = load_scenario("3v1-fan")
    errors: list[BaseException] = []
    tasks: list[asyncio.Task[None]] = []

    async def guarded(bridge: Any, sitl: Any) -> None:
        try:
            await script(bridge, sitl)
        except Exception as exc:  # reported after the engagement
            errors.append(exc)

    def start(bridge: Any, sitl: Any) -> None:
        gcs.start()
        tasks.append(asyncio.get_running_loop().create_task(guarded(bridge, sitl)))

    try:
        result = await fly_embedded(
            sc,
            resolve_policy("heuristic", sc),
            seed=2,
            speedup=SPEEDUP,
            config=PATIENT,
            on_start=start,
            forward=[gcs.url],
            **kw,
        )
        unfinished = [t for t in tasks if not t.done()]
        for t in unfinished:
            t.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
    finally:
        await gcs.close()
    if errors:
        raise errors[0]
    if unfinished:
        raise AssertionError(f"the engagement ended first: {result.reason} {result.events}")
    return result


async def _when_engaged(bridge: Any) -> None:
    deadline = time.monotonic() + WAIT_S
    while not bridge.controller.engaged:
        if time.monotonic() > deadline:
            raise AssertionError("the engagement never started")
        await asyncio.sleep(0.01)


async def _take_two(gcs: OtherGcs, bridge: Any) -> None:
    """The other GCS sends pursuers 2 and 3 home: a pilot taking over, twice."""
    for sysid in (2, 3):
        mark = len(gcs.received)
        gcs.command(sysid, mavlink2.MAV_CMD_DO_SET_MODE, *PX4_RTL)
        await gcs.wait_for(
            lambda s=sysid, m=mark: gcs.ack(s, mavlink2.MAV_CMD_DO_SET_MODE, m) is not None,
            f"the DO_SET_MODE ack of {sysid}",
        )
        ack = gcs.ack(sysid, mavlink2.MAV_CMD_DO_SET_MODE, mark)
        assert ack.result == mavlink2.MAV_RESULT_ACCEPTED
        assert (ack.target_system, ack.target_component) == (CLIENT_SYSID, 190)


# ---------------------------------------------------------------------- whole engagements
async def test_other_gcs_watches_commands_and_takes_over() -> None:
    gcs = OtherGcs()
    seen: dict[str, Any] = {}

    async def script(bridge: Any, sitl: Any) -> None:
        seen["bridge"] = bridge
        await _when_engaged(bridge)
        mark = len(gcs.received)
        await gcs.wait_for(_seen_all(gcs, mark, [1, 2, 3, 101]), "every vehicle's state")
        # Its command reaches the vehicle, and the vehicle's answers come back to it.
        mark = len(gcs.received)
        gcs.command(1, mavlink2.MAV_CMD_REQUEST_MESSAGE, mavlink2.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
        await gcs.wait_for(
            lambda: any(m.get_type() == "AUTOPILOT_VERSION" for m in gcs.received[mark:]),
            "AUTOPILOT_VERSION from system 1",
        )
        ack = gcs.ack(1, mavlink2.MAV_CMD_REQUEST_MESSAGE, mark)
        assert ack is not None and ack.result == mavlink2.MAV_RESULT_ACCEPTED
        seen["engaged_when_taken"] = bridge.controller.engaged
        await _take_two(gcs, bridge)

    result = await _fly_with(gcs, script)
    # The mode changes it sent released those two, as a pilot's would; the bridge held
    # the one it still flew, and the team of one ended the engagement.
    assert sorted(result.released) == [2, 3], result.events
    assert result.held == [1]
    assert result.outcome == "aborted" and "1 pursuer(s) left" in result.reason
    kinds = [(e.kind, e.sysid) for e in result.events]
    assert ("released", 2) in kinds and ("released", 3) in kinds
    requests = [e for e in result.events if e.kind == "forward-mode-request"]
    assert len(requests) == 2 and "system 2" in requests[0].text
    # The bridge's own command acks (to 255/190) were never sent to the other GCS.
    assert not [
        m for m in gcs.received if m.get_type() == "COMMAND_ACK" and m.target_system != CLIENT_SYSID
    ]
    st = seen["bridge"].forward_stats()[gcs.url]
    assert st["to_gcs"] > 0 and st["filtered"] > 0 and st["mode_requests"] == 2
    assert st["unroutable"] == 0 and f"{CLIENT_SYSID}/190" in st["systems"]


async def test_signed_frames_are_forwarded_with_their_signatures() -> None:
    gcs = OtherGcs(key=KEY)
    accepted: set[bytes] = set()  # every frame the bridge's link accepted, as received
    seen: dict[str, Any] = {}

    async def script(bridge: Any, sitl: Any) -> None:
        seen["sitl"] = sitl
        bridge.links[0].frame_listeners.append(
            lambda msg, link, addr: accepted.add(bytes(msg.get_msgbuf()))
        )
        await _when_engaged(bridge)
        mark = len(gcs.received)
        await gcs.wait_for(_seen_all(gcs, mark, [1, 2, 3, 101]), "every vehicle's state")
        # Its own signed command is verified by the vehicle and answered.
        mark = len(gcs.received)
        gcs.command(1, mavlink2.MAV_CMD_REQUEST_MESSAGE, mavlink2.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
        await gcs.wait_for(
            lambda: gcs.ack(1, mavlink2.MAV_CMD_REQUEST_MESSAGE, mark) is not None, "the ack"
        )
        # An unsigned command through the same relay is dropped by the vehicle, counted.
        before = sitl.counters()["signing"]["unsigned"]
        enc = mavlink2.MAVLink(None, srcSystem=CLIENT_SYSID, srcComponent=190)
        frame = enc.command_long_encode(1, 1, mavlink2.MAV_CMD_REQUEST_MESSAGE, 0, 148, *[0] * 6)
        gcs.conn.write(bytes(frame.pack(enc)))
        await gcs.wait_for(
            lambda: sitl.counters()["signing"]["unsigned"] > before, "the vehicle drop it"
        )
        await _take_two(gcs, bridge)

    result = await _fly_with(gcs, script, signing_key=KEY)
    assert sorted(result.released) == [2, 3], result.events
    from_vehicles = [m for m in gcs.received if m.get_srcSystem() in (1, 2, 3, 101)]
    assert len(from_vehicles) > 20
    verifier = Verifier(SigningConfig(KEY))
    for m in from_vehicles:
        buf = bytes(m.get_msgbuf())
        assert buf[2] & 0x01, f"{m.get_type()} from {m.get_srcSystem()} lost its signature"
        assert buf in accepted, "a forwarded frame differs from the one the vehicle sent"
        assert verifier.check(buf) is Verdict.ACCEPTED
    assert seen["sitl"].counters()["signing"]["bad_signature"] == 0


# ---------------------------------------------------------------------- routing rules
class FakeVehicle:
    """A raw UDP socket speaking for one system id to the bridge's link."""

    def __init__(self, sysid: int, bridge_port: int) -> None:
        self.sysid = sysid
        self.enc = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=1)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.setblocking(False)
        self.dest = ("127.0.0.1", bridge_port)
        self.sent: list[bytes] = []

    def send(self, msg: Any) -> bytes:
        buf = bytes(msg.pack(self.enc))
        self.enc.seq = (self.enc.seq + 1) % 256
        self.sock.sendto(buf, self.dest)
        self.sent.append(buf)
        return buf

    def heartbeat(self) -> bytes:
        return self.send(self.enc.heartbeat_encode(2, 12, 129, 0, 4))

    def drain(self) -> list[Any]:
        parser = mavlink2.MAVLink(None)
        out: list[Any] = []
        while True:
            try:
                data = self.sock.recv(4096)
            except BlockingIOError:
                return out
            out.extend(parser.parse_buffer(data) or ())

    def close(self) -> None:
        self.sock.close()


async def _until(pred: Callable[[], bool], what: str) -> None:
    deadline = time.monotonic() + WAIT_S
    while not pred():
        if time.monotonic() > deadline:
            raise AssertionError(f"never: {what}")
        await asyncio.sleep(0.005)


async def test_routing_by_target_system_as_mavlink_router() -> None:
    gcs = OtherGcs()
    link = MavLink("udpin:127.0.0.1:0")
    async with link, Forwarder([gcs.url], [link]) as fwd:
        assert link.local_address is not None
        v7, v8 = FakeVehicle(7, link.local_address[1]), FakeVehicle(8, link.local_address[1])
        gcs.start()
        try:
            hb7, hb8 = v7.heartbeat(), v8.heartbeat()
            await gcs.wait_for(
                lambda: {bytes(m.get_msgbuf()) for m in gcs.received} >= {hb7, hb8},
                "both heartbeats, byte for byte",
            )
            # Frames for another system stay away from it (a COMMAND_ACK for the bridge).
            v7.send(v7.enc.command_ack_encode(400, 0, 0, 0, 255, 190))
            await _until(lambda: fwd.stats()[gcs.url]["filtered"] == 1, "the ack filtered")
            # The GCS's command for 8 reaches 8 only; its heartbeat (no target) both.
            gcs.command(8, mavlink2.MAV_CMD_REQUEST_MESSAGE, 148)
            gcs.conn.mav.heartbeat_send(6, 8, 0, 0, 4)
            got7: list[Any] = []
            got8: list[Any] = []

            def both_heartbeats() -> bool:
                got7.extend(v7.drain())
                got8.extend(v8.drain())
                return all(any(m.get_type() == "HEARTBEAT" for m in g) for g in (got7, got8))

            await _until(both_heartbeats, "the GCS heartbeat at both vehicles")
            await _until(
                lambda: bool(got8.extend(v8.drain()))
                or any(m.get_type() == "COMMAND_LONG" for m in got8),
                "the command at 8",
            )
            assert not [m for m in got7 + v7.drain() if m.get_type() == "COMMAND_LONG"]
            cmd = next(m for m in got8 if m.get_type() == "COMMAND_LONG")
            assert cmd.get_srcSystem() == CLIENT_SYSID and cmd.target_system == 8
            # Now the GCS is known (250/190): an ack for it goes to it.
            ack = v8.send(v8.enc.command_ack_encode(512, 0, 0, 0, CLIENT_SYSID, 190))
            await gcs.wait_for(
                lambda: ack in {bytes(m.get_msgbuf()) for m in gcs.received}, "its ack"
            )
            # A system nobody has heard of, and garbage: counted, dropped, nothing breaks.
            gcs.command(42, mavlink2.MAV_CMD_REQUEST_MESSAGE, 148)
            gcs.conn.write(b"\xfd\x09garbage that is not a frame")
            await _until(
                lambda: fwd.stats()[gcs.url]["unroutable"] == 1
                and fwd.stats()[gcs.url]["garbage"] >= 1,
                "the unroutable frame and the garbage counted",
            )
            # Only the target itself is heard: a stranger writing to the forward socket
            # reaches no vehicle (the socket is connected to the target's address).
            sock = fwd.targets[0].transport.get_extra_info("sockname")  # type: ignore[union-attr]
            stranger = FakeVehicle(250, sock[1])
            stranger.send(stranger.enc.command_long_encode(7, 1, 400, 0, 0, 0, 0, 0, 0, 0, 0))
            stranger.close()
            hb = v7.heartbeat()
            await gcs.wait_for(
                lambda: hb in {bytes(m.get_msgbuf()) for m in gcs.received}, "still relaying"
            )
            assert not [m for m in v7.drain() if m.get_type() == "COMMAND_LONG"]
            st = fwd.stats()[gcs.url]
            assert st["to_vehicles"] == 2 and st["mode_requests"] == 0  # the command, the heartbeat
        finally:
            v7.close()
            v8.close()
            await gcs.close()
    assert fwd._from_vehicle not in link.frame_listeners  # unhooked on exit


async def test_a_mode_request_is_reported_for_the_engagement_log() -> None:
    gcs = OtherGcs()
    link = MavLink("udpin:127.0.0.1:0")
    requests: list[tuple[int, str]] = []
    fwd = Forwarder([gcs.url], [link], on_mode_request=lambda s, t: requests.append((s, t)))
    async with link, fwd:
        assert link.local_address is not None
        v = FakeVehicle(3, link.local_address[1])
        gcs.start()
        try:
            v.heartbeat()
            await gcs.wait_for(lambda: bool(gcs.received), "a heartbeat")
            gcs.command(3, mavlink2.MAV_CMD_DO_SET_MODE, *PX4_RTL)
            gcs.conn.mav.set_mode_send(0, 1, 4 << 16)
            gcs.command(3, mavlink2.MAV_CMD_NAV_LAND)
            await _until(lambda: len(requests) == 3, "three mode requests")
        finally:
            v.close()
            await gcs.close()
    assert [s for s, _ in requests] == [3, 0, 3]
    assert "DO_SET_MODE (1, 4, 5)" in requests[0][1] and "every vehicle" in requests[1][1]
    assert "NAV_LAND" in requests[2][1]


async def test_nobody_listening_is_counted_not_fatal() -> None:
    link = MavLink("udpin:127.0.0.1:0")
    url = f"udp:127.0.0.1:{free_udp_port()}"  # nothing listens there
    async with link, Forwarder([url], [link]) as fwd:
        assert link.local_address is not None
        v = FakeVehicle(7, link.local_address[1])
        try:
            await _until(
                lambda: bool(v.heartbeat()) and fwd.stats()[url]["send_errors"] > 0,
                "the kernel's port-unreachable counted",
            )
        finally:
            v.close()
    assert link.stats.handler_errors == 0


# ---------------------------------------------------------------------- bad input
@pytest.mark.parametrize(
    ("text", "why"),
    [
        ("udpin:127.0.0.1:14550", "udpin: is not a forward target"),
        ("tcp:127.0.0.1:5760", "tcp: is not a forward target"),
        ("udp:127.0.0.1", "expected udp:HOST:PORT"),
        ("127.0.0.1:14550", "expected udp:HOST:PORT"),
        ("udp::14550", "no host"),
        ("udp:127.0.0.1:0", "port 0 is out of range 1..65535"),
        ("udp:127.0.0.1:70000", "port 70000 is out of range"),
        ("udp:127.0.0.1:qgc", "port 'qgc' is not a number"),
        ("udp:bad_host!:14550", "neither an IP address nor a host name"),
        ("", "expected udp:HOST:PORT"),
    ],
)
def test_bad_forward_targets_are_refused_by_name(text: str, why: str) -> None:
    with pytest.raises(ForwardUrlError) as err:
        parse_forward_url(text)
    assert why in str(err.value) and repr(text) in str(err.value)


def test_good_forward_targets_and_duplicates() -> None:
    assert parse_forward_url(" udp:127.0.0.1:14550 ") == ForwardUrl("127.0.0.1", 14550)
    assert str(parse_forward_url("udp:[::1]:14551")) == "udp:[::1]:14551"
    assert parse_forward_url("udp:qgc.example:14550").host == "qgc.example"
    with pytest.raises(ForwardUrlError, match="given twice"):
        parse_forward_urls(["udp:127.0.0.1:14550", "udp:127.0.0.1:14550"])
    with pytest.raises(ForwardUrlError, match="udpout: is not a forward target"):
        Forwarder(["udp:127.0.0.1:14550", "udpout:127.0.0.1:14551"], [])
