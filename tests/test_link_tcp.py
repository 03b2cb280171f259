"""A ``tcp:`` link reconnects with bounded backoff, against a real asyncio TCP server.

The mock SITL speaks UDP only, so the peer here is a real loopback TCP server writing
pymavlink-encoded frames, as a vehicle's (or mavlink-router's) TCP port does.
"""

from __future__ import annotations

import asyncio
import random
import socket
from typing import Any

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from swarmctl.errors import LinkError
from swarmctl.link import LinkEvent, MavLink, Reconnect

FAST = Reconnect(initial_delay_s=0.05, max_delay_s=0.2, start_attempts=50, connect_timeout_s=2.0)


def _heartbeats(sysid: int, n: int) -> list[bytes]:
    enc = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=1)
    out = []
    for _ in range(n):
        msg = enc.heartbeat_encode(2, 12, 128 | 1, 0, 4)
        out.append(bytes(msg.pack(enc)))
        enc.seq = (enc.seq + 1) % 256
    return out


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


async def _until(pred: Any, timeout_s: float = 10.0) -> None:
    async with asyncio.timeout(timeout_s):
        while not pred():
            await asyncio.sleep(0.01)


class _Peer:
    """A TCP 'vehicle': connection n writes heartbeats of system id 10 + n."""

    def __init__(self, first: Any = None) -> None:
        self.connections = 0
        self.first = first  # what the first connection does instead (then returns)
        self.writers: list[asyncio.StreamWriter] = []

    async def serve(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        self.connections += 1
        n = self.connections
        self.writers.append(writer)
        try:
            if n == 1 and self.first is not None:
                await self.first(writer)
                return
            for frame in _heartbeats(10 + n, 10_000):
                writer.write(frame)
                await writer.drain()
                await asyncio.sleep(0.01)
        except (ConnectionError, asyncio.CancelledError):
            pass
        finally:
            writer.close()


class _Collector:
    def __init__(self) -> None:
        self.sysids: list[int] = []

    def __call__(self, msg: Any, link: MavLink, addr: Any) -> None:
        assert msg.get_type() == "HEARTBEAT"
        self.sysids.append(msg.get_srcSystem())


async def test_peer_closes_mid_stream_link_reconnects_and_frames_flow_again() -> None:
    async def first(writer: asyncio.StreamWriter) -> None:
        frames = _heartbeats(11, 4)
        writer.write(b"".join(frames[:3]) + frames[3][:9])  # three and a half frames
        await writer.drain()
        await asyncio.sleep(0.05)

    peer = _Peer(first)
    server = await asyncio.start_server(peer.serve, "127.0.0.1", 0)
    port = server.sockets[0].getsockname()[1]
    coll = _Collector()
    events: list[LinkEvent] = []
    async with server:
        link = MavLink(f"tcp:127.0.0.1:{port}", coll, reconnect=FAST)
        link.listeners.append(events.append)
        async with link:
            await _until(lambda: coll.sysids.count(12) >= 5)
            assert link.connected
            st = link.stats
            assert (st.disconnects, st.reconnects) == (1, 1)
            # The half frame of the old connection was dropped with its parser: it never
            # glued onto the new connection's bytes into a bad CRC or a phantom frame.
            assert st.bad_crc == 0 and st.garbage == 0
            assert coll.sysids[:3] == [11, 11, 11] and set(coll.sysids[3:]) == {12}
            kinds = [(e.kind, e.reconnect) for e in events]
            assert kinds == [("connected", False), ("disconnected", False), ("connected", True)]
            assert "peer closed" in events[1].text
            assert link.stats.as_dict()["reconnects"] == 1


async def test_server_not_up_at_start_retries_then_connects() -> None:
    port = _free_port()
    peer = _Peer()
    coll = _Collector()
    events: list[LinkEvent] = []
    link = MavLink(f"tcp:127.0.0.1:{port}", coll, reconnect=FAST)
    link.listeners.append(events.append)
    opening = asyncio.create_task(link.__aenter__())
    await _until(lambda: link.stats.connect_failures >= 2)
    assert not opening.done()  # still retrying: awaiting, never blocking the loop
    server = await asyncio.start_server(peer.serve, "127.0.0.1", port)
    async with server:
        try:
            await asyncio.wait_for(opening, 10)
            await _until(lambda: len(coll.sysids) >= 3)
            failed = [e for e in events if e.kind == "connect-failed"]
            assert len(failed) == link.stats.connect_failures >= 2
            assert all(e.retry_in_s is not None and e.retry_in_s <= 0.2 * 1.1 for e in failed)
            assert "refused" in failed[0].text.lower()
            assert events[-1].kind == "connected" and not events[-1].reconnect
            assert link.stats.reconnects == 0  # a first connection, not a reconnection
        finally:
            await link.close()


async def test_start_attempts_are_bounded_then_a_link_error() -> None:
    port = _free_port()
    cfg = Reconnect(initial_delay_s=0.01, max_delay_s=0.02, start_attempts=3)
    link = MavLink(f"tcp:127.0.0.1:{port}", reconnect=cfg)
    with pytest.raises(LinkError) as err:
        async with link:
            pass
    assert f"tcp:127.0.0.1:{port}" in str(err.value) and "after 3 attempts" in str(err.value)
    assert link.stats.connect_failures == 3


async def test_close_during_backoff_ends_cleanly() -> None:
    peer = _Peer()
    server = await asyncio.start_server(peer.serve, "127.0.0.1", 0)
    port = server.sockets[0].getsockname()[1]
    coll = _Collector()
    slow = Reconnect(initial_delay_s=0.05, max_delay_s=5.0, factor=4.0, connect_timeout_s=2.0)
    link = MavLink(f"tcp:127.0.0.1:{port}", coll, reconnect=slow)
    async with link:
        await _until(lambda: len(coll.sysids) >= 2)
        server.close()  # stop listening, then drop the live connection
        for w in peer.writers:
            w.transport.abort()
        await server.wait_closed()
        await _until(lambda: link.stats.connect_failures >= 2)  # now in a long backoff
        assert not link.connected
        link.send(link.mav.heartbeat_encode(6, 8, 0, 0, 0))  # while down: dropped, counted
        assert link.stats.send_errors >= 1
    # Closed mid-backoff: no reconnection task is left, and no attempt follows.
    assert link.closed.is_set()
    assert not [t for t in asyncio.all_tasks() if t.get_name().startswith("reconnect ")]
    failures = link.stats.connect_failures
    await asyncio.sleep(0.3)
    assert link.stats.connect_failures == failures


async def test_without_reconnect_a_drop_closes_the_link() -> None:
    async def first(writer: asyncio.StreamWriter) -> None:
        writer.write(_heartbeats(11, 1)[0])
        await writer.drain()

    peer = _Peer(first)
    server = await asyncio.start_server(peer.serve, "127.0.0.1", 0)
    port = server.sockets[0].getsockname()[1]
    events: list[LinkEvent] = []
    async with server:
        link = MavLink(f"tcp:127.0.0.1:{port}", _Collector(), reconnect=None)
        link.listeners.append(events.append)
        async with link:
            await asyncio.wait_for(link.closed.wait(), 5)
            assert link.stats.disconnects == 1 and link.stats.reconnects == 0
            assert [e.kind for e in events] == ["connected", "disconnected"]
        assert peer.connections == 1


def test_backoff_is_bounded_and_jittered() -> None:
    cfg = Reconnect(initial_delay_s=0.5, max_delay_s=8.0, factor=2.0, jitter=0.1)
    rng = random.Random(1)
    delays = [cfg.delay_s(n, rng) for n in range(1, 12)]
    for n, d in enumerate(delays, start=1):
        base = min(8.0, 0.5 * 2.0 ** (n - 1))
        assert base * 0.9 <= d <= base * 1.1
    assert max(delays) <= 8.0 * 1.1
    for bad in (
        {"initial_delay_s": 0.0},
        {"initial_delay_s": 9.0},
        {"factor": 0.5},
        {"jitter": 1.0},
        {"start_attempts": 0},
        {"connect_timeout_s": 0.0},
    ):
        with pytest.raises(ValueError, match="Reconnect"):
            Reconnect(**bad)  # type: ignore[arg-type]


class _TcpToMock:
    """A TCP front for the mock's UDP port, as mavlink-router's TCP server is for a
    vehicle: frames from the TCP client go out one per datagram, datagrams back to it."""

    def __init__(self) -> None:
        self.sock: socket.socket | None = None
        self.writer: asyncio.StreamWriter | None = None
        self.mock_addr: tuple[str, int] | None = None
        self.connections = 0

    async def open(self) -> tuple[str, int]:
        sock = self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.bind(("127.0.0.1", 0))
        sock.setblocking(False)
        asyncio.get_running_loop().add_reader(sock.fileno(), self._drain)
        return sock.getsockname()[:2]

    def _drain(self) -> None:
        # Everything queued, not one datagram per loop pass (asyncio's datagram
        # transport): a loaded host must not leave telemetry waiting in the socket.
        assert self.sock is not None
        while True:
            try:
                data = self.sock.recv(65536)
            except BlockingIOError:
                return
            w = self.writer
            if w is not None and not w.is_closing():
                w.write(data)

    def close(self) -> None:
        if self.sock is not None:
            asyncio.get_running_loop().remove_reader(self.sock.fileno())
            self.sock.close()

    async def serve(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        self.connections += 1
        self.writer = writer
        parser = mavlink2.MAVLink(None)
        parser.robust_parsing = True
        try:
            while data := await reader.read(4096):
                for msg in parser.parse_buffer(data) or ():
                    if self.sock is not None and self.mock_addr is not None:
                        self.sock.sendto(bytes(msg.get_msgbuf()), self.mock_addr)
        except (ConnectionError, asyncio.CancelledError):
            pass  # a reset, or the server closing at the end of the test
        finally:
            writer.close()

    def drop(self) -> None:
        """The TCP connection resets (a router restart, a radio bridge rebooting)."""
        if self.writer is not None:
            self.writer.transport.abort()
            self.writer = None


async def test_engagement_over_tcp_survives_a_dropped_connection() -> None:
    from policy.registry import resolve_policy
    from sitl_mock.mavlink import MockSitl
    from swarmcore.clock import VirtualClock
    from swarmcore.scenario import load_scenario
    from swarmctl.bridge import Bridge
    from swarmctl.engagement import EngagementConfig, run_engagement

    sc = load_scenario("3v1-fan")
    sc = sc.model_copy(update={"capture": sc.capture.model_copy(update={"radius_m": 150.0})})
    # Paced lockstep (at most 2x real time): a loaded host slows simulated time instead of
    # starving the telemetry behind the proxy's Python hop (at load 10 on a 2x scaled clock
    # the reconnect came after PX4's offboard-loss failsafe and the run aborted).
    clock = VirtualClock(max_speedup=2.0)
    proxy = _TcpToMock()
    udp_addr = await proxy.open()
    server = await asyncio.start_server(proxy.serve, "127.0.0.1", 0)
    port = server.sockets[0].getsockname()[1]
    bridge = Bridge(sc, [f"tcp:127.0.0.1:{port}"], resolve_policy("heuristic", sc), clock=clock)
    bridge.links[0].reconnect = FAST
    cfg = EngagementConfig(discover_timeout_s=5.0, position_timeout_s=5.0)

    async def drop_once_engaged() -> None:
        while not bridge.controller.engaged:
            await asyncio.sleep(0.01)
        await asyncio.sleep(0.2)
        proxy.drop()

    try:
        async with (
            server,
            bridge,
            MockSitl(sc, seed=3, clock=clock, gcs=udp_addr, start_on_engage=True) as sitl,
        ):
            proxy.mock_addr = ("127.0.0.1", sitl.gcs_local_port)
            clock.start()
            dropper = asyncio.create_task(drop_once_engaged())
            try:
                result = await run_engagement(bridge, cfg)
            finally:
                dropper.cancel()
                await clock.stop()
    finally:
        proxy.close()
    assert result.outcome == "captured", "\n".join(
        [result.reason, *(str(e.as_dict()) for e in result.events), str(result.links)]
    )
    kinds = [e.kind for e in result.events]
    assert "link-disconnected" in kinds and "link-connected" in kinds
    assert kinds.index("engaged") < kinds.index("link-disconnected")
    assert kinds.index("link-disconnected") < kinds.index("link-connected")
    link = result.links[f"tcp:127.0.0.1:{port}"]
    assert link["disconnects"] == 1 and link["reconnects"] == 1
    assert proxy.connections == 2 and sorted(result.held) == [1, 2, 3]
