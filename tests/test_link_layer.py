"""The asyncio link layer against real pymavlink peers over real loopback sockets."""

from __future__ import annotations

import asyncio
import socket
from typing import Any

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from swarmctl.errors import LinkError, LinkUrlError
from swarmctl.link import MavLink, parse_link_url


def _vehicle_encoder(sysid: int) -> Any:
    return mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=1)


def _heartbeat(enc: Any) -> bytes:
    msg = enc.heartbeat_encode(2, 12, 128 | 1, 4 << 16 | 3 << 24, 4)
    buf = bytes(msg.pack(enc))
    enc.seq = (enc.seq + 1) % 256
    return buf


class _Collector:
    def __init__(self) -> None:
        self.msgs: list[tuple[Any, Any]] = []
        self.got = asyncio.Event()

    def __call__(self, msg: Any, link: MavLink, addr: Any) -> None:
        self.msgs.append((msg, addr))
        self.got.set()


async def _until(pred: Any, timeout_s: float = 3.0) -> None:
    async with asyncio.timeout(timeout_s):
        while not pred():
            await asyncio.sleep(0.01)


def test_url_parsing() -> None:
    assert str(parse_link_url("udpin:0.0.0.0:14550")) == "udpin:0.0.0.0:14550"
    assert parse_link_url("udp:127.0.0.1:5").kind == "udpin"
    assert parse_link_url("udpout:localhost:14540").port == 14540
    assert parse_link_url("tcp:127.0.0.1:5760").kind == "tcp"
    for bad in ("serial:/dev/ttyUSB0", "udpin:14550", "udpout:h:0", "udpout:h:70000", "x"):
        with pytest.raises(LinkUrlError) as err:
            parse_link_url(bad)
        assert bad in str(err.value)


async def test_udpin_decodes_counts_garbage_and_replies_to_sender(
    caplog: pytest.LogCaptureFixture,
) -> None:
    coll = _Collector()
    async with MavLink("udpin:127.0.0.1:0", coll) as link:
        assert link.local_address is not None
        port = link.local_address[1]
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.bind(("127.0.0.1", 0))
        sock.setblocking(False)
        try:
            enc = _vehicle_encoder(7)
            good = _heartbeat(enc)
            sock.sendto(good, ("127.0.0.1", port))
            bad_crc = bytearray(_heartbeat(enc))
            bad_crc[-1] ^= 0xFF
            sock.sendto(bytes(bad_crc), ("127.0.0.1", port))
            sock.sendto(b"\x00\x01garbage that is not mavlink" * 3, ("127.0.0.1", port))
            sock.sendto(good[:7], ("127.0.0.1", port))  # truncated frame
            # A message id the dialect does not know: a valid frame with msgid 0xABCDE.
            unknown = bytearray(good)
            unknown[7:10] = (0xABCDE).to_bytes(3, "little")
            sock.sendto(bytes(unknown), ("127.0.0.1", port))
            # Two frames in one datagram both arrive.
            sock.sendto(_heartbeat(enc) + _heartbeat(enc), ("127.0.0.1", port))
            await _until(lambda: len(coll.msgs) >= 3 and link.stats.unknown_ids >= 1)
            st = link.stats
            assert st.received == 3
            assert st.bad_crc == 1
            assert st.garbage >= 2
            assert st.unknown_ids == 1
            # The warning names the frame's id (pymavlink's MAVLink_unknown.id reads 0).
            assert f"unknown MAVLink message id {0xABCDE} (ignored)" in caplog.text
            assert all(m.get_type() == "HEARTBEAT" and m.get_srcSystem() == 7 for m, _ in coll.msgs)
            # Replies go to the sender's address.
            peer = coll.msgs[0][1]
            assert peer == sock.getsockname()
            link.send(link.mav.command_long_encode(7, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0), peer)
            loop = asyncio.get_running_loop()
            async with asyncio.timeout(3):
                data = await loop.sock_recv(sock, 2048)
            parser = mavlink2.MAVLink(None)
            (reply,) = parser.parse_buffer(data)
            assert reply.get_type() == "COMMAND_LONG"
            assert (reply.get_srcSystem(), reply.get_srcComponent()) == (255, 190)
            assert data[0] == 0xFD  # MAVLink 2 framing
        finally:
            sock.close()


async def test_udpout_and_sequence_numbers() -> None:
    # The "vehicle" listens (as PX4's API link does); the GCS sends first.
    server = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    server.bind(("127.0.0.1", 0))
    server.setblocking(False)
    port = server.getsockname()[1]
    coll = _Collector()
    loop = asyncio.get_running_loop()
    try:
        async with MavLink(f"udpout:127.0.0.1:{port}", coll) as link:
            for _ in range(3):
                link.send(mavlink2.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3))
            parser = mavlink2.MAVLink(None)
            seqs = []
            async with asyncio.timeout(3):
                while len(seqs) < 3:
                    data, gcs_addr = await loop.sock_recvfrom(server, 2048)
                    seqs += [m.get_seq() for m in parser.parse_buffer(data) or []]
            assert seqs == [0, 1, 2]
            server.sendto(_heartbeat(_vehicle_encoder(3)), gcs_addr)
            await asyncio.wait_for(coll.got.wait(), 3)
            assert coll.msgs[0][0].get_srcSystem() == 3
            assert link.stats.sent == 3
    finally:
        server.close()


async def test_tcp_stream_reassembles_split_frames() -> None:
    coll = _Collector()
    enc = _vehicle_encoder(5)
    frames = b"".join(_heartbeat(enc) for _ in range(4))

    async def serve(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        # Split frames across writes: a stream link must keep parser state.
        for i in range(0, len(frames), 5):
            writer.write(frames[i : i + 5])
            await writer.drain()
            await asyncio.sleep(0.001)
        await reader.read(100)
        writer.close()

    server = await asyncio.start_server(serve, "127.0.0.1", 0)
    port = server.sockets[0].getsockname()[1]
    async with server, MavLink(f"tcp:127.0.0.1:{port}", coll) as link:
        await _until(lambda: len(coll.msgs) == 4)
        assert link.stats.garbage == 0 and link.stats.bad_crc == 0


async def test_open_failure_is_a_link_error() -> None:
    with pytest.raises(LinkError) as err:
        async with MavLink("tcp:127.0.0.1:1", reconnect=None):  # one attempt, no backoff
            pass
    assert "tcp:127.0.0.1:1" in str(err.value)


async def test_failing_handler_is_counted_not_fatal() -> None:
    calls = []

    def handler(msg: Any, link: MavLink, addr: Any) -> None:
        calls.append(msg)
        raise RuntimeError("boom")

    async with MavLink("udpin:127.0.0.1:0", handler) as link:
        assert link.local_address is not None
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            enc = _vehicle_encoder(9)
            for _ in range(2):
                sock.sendto(_heartbeat(enc), link.local_address)
            await _until(lambda: len(calls) == 2)
            assert link.stats.handler_errors == 2
        finally:
            sock.close()
