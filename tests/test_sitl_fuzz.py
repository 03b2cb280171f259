"""Fuzzing the running mock SITL (hypothesis): random and mutated MAVLink datagrams.

Valid frames of many message types (commands with arbitrary parameters, setpoints,
parameter and stream requests, FTP, MAVLink 1 and 2, signed with the right key, the
wrong key or not at all) are mutated (bits flipped, truncated, length and id bytes
changed, bytes inserted or deleted, frames glued together) and sent over a real UDP
socket to a mock running in its own thread's event loop, on a paced lockstep clock (a slow
host slows its simulated time down instead of making it catch up in bursts that starve
the fuzzer's thread). After every datagram:

- the mock is alive and no handler, dispatcher or world step has raised;
- every datagram is counted exactly once: accepted, ignored (well framed, nothing
  dispatched) or bad;
- an intact frame is accepted (signing off, or correctly signed) or ignored (signing
  on, and unsigned or MAVLink 1);
- with signing on, every frame that reached the verifier has one verdict, and only
  the accepted ones were dispatched.
"""

from __future__ import annotations

import asyncio
import contextlib
import socket
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from sitl_mock.mavlink import MockSitl
from sitl_mock.mavlink.dialect import mavlink
from swarmcore import load_scenario
from swarmcore.clock import VirtualClock
from swarmcore.signing import Signer, SigningConfig

KEY = bytes(range(200, 232))
WRONG_KEY = bytes(range(10, 42))
SIGNER = Signer(SigningConfig(KEY, 1))
WRONG = Signer(SigningConfig(WRONG_KEY, 1))
#: the mock's simulated seconds per wall second at most (its world steps while fuzzed)
MAX_SPEEDUP = 2.0


class RunningMock:
    """A MockSitl serving from a background thread; counters read inside its loop."""

    def __init__(self, signing_key: bytes | None, faults: dict[str, Any] | None = None) -> None:
        self._key = signing_key
        self._faults = faults
        self._ready = threading.Event()
        self._loop = asyncio.new_event_loop()
        self._stop: asyncio.Event | None = None
        self.sitl: MockSitl | None = None
        self.error: BaseException | None = None
        self._thread = threading.Thread(target=self._main, name="fuzzed-mock", daemon=True)
        self._thread.start()
        if not self._ready.wait(30.0) or self.sitl is None:
            raise RuntimeError(f"mock did not start: {self.error!r}")
        self.addr = ("127.0.0.1", self.port)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sent = 0

    def _main(self) -> None:
        asyncio.set_event_loop(self._loop)
        try:
            self._loop.run_until_complete(self._serve())
        except BaseException as exc:  # reported by the test, never swallowed
            self.error = exc
            self._ready.set()

    async def _serve(self) -> None:
        self._stop = asyncio.Event()
        clock = VirtualClock(max_speedup=MAX_SPEEDUP)
        async with MockSitl(
            load_scenario("3v1-triangle"),
            clock=clock,
            gcs=None,
            signing_key=self._key,
            faults=self._faults,
        ) as sitl:
            clock.start()
            self.sitl = sitl
            self.port = sitl.gcs_local_port
            self._ready.set()
            try:
                await self._stop.wait()
            finally:
                await clock.stop()

    def call(self, fn: Any) -> Any:
        async def run() -> Any:
            return fn()

        return asyncio.run_coroutine_threadsafe(run(), self._loop).result(10.0)

    def send(self, datagram: bytes) -> dict[str, Any]:
        """Send one datagram and return the counters once the mock has handled it."""
        self.sock.sendto(datagram, self.addr)
        self.sent += 1
        deadline = time.monotonic() + 10.0
        while time.monotonic() < deadline:
            c = self.call(self._snapshot)
            if c["datagrams_rx"] >= self.sent:
                return c
            time.sleep(0.0005)
        raise AssertionError("the mock stopped receiving")

    def _snapshot(self) -> dict[str, Any]:
        assert self.sitl is not None
        c = self.sitl.counters()
        c["alive"] = self.sitl.is_running
        return c

    def close(self) -> None:
        if self._stop is not None:
            self._loop.call_soon_threadsafe(self._stop.set)
        self._thread.join(10.0)
        self.sock.close()


@pytest.fixture(
    scope="module",
    params=[(None, None), (KEY, None), (KEY, {"loss_pct": 20.0, "seed": 1})],
    ids=["unsigned-mock", "signed-mock", "signed-lossy-mock"],
)
def running(request: pytest.FixtureRequest) -> Iterator[RunningMock]:
    mock = RunningMock(*request.param)
    yield mock
    mock.close()
    assert mock.error is None


# ------------------------------------------------------------ strategies
floats = st.one_of(
    st.floats(width=32, allow_nan=True, allow_infinity=True), st.sampled_from([0.0, 1.0, 6.0])
)
sysids = st.sampled_from([0, 1, 2, 3, 101, 77])
u8 = st.integers(0, 255)
u16 = st.integers(0, 0xFFFF)


@st.composite
def messages(draw: st.DrawFn) -> mavlink.MAVLink_message:
    kind = draw(st.integers(0, 9))
    tgt = draw(sysids)
    if kind == 0:
        cmd = draw(st.sampled_from([400, 176, 20, 21, 512, 511, 510, 520, 31010, draw(u16)]))
        p = [draw(floats) for _ in range(7)]
        return mavlink.MAVLink_command_long_message(tgt, draw(u8), cmd, draw(u8), *p)
    if kind == 1:
        q = [draw(floats) for _ in range(4)]
        return mavlink.MAVLink_set_attitude_target_message(
            0, tgt, 1, draw(u8), q, draw(floats), draw(floats), draw(floats), draw(floats)
        )
    if kind == 2:
        name = draw(st.sampled_from([b"MPC_THR_HOVER", b"COM_OF_LOSS_T", b"MAV_SYS_ID", b"X"]))
        return mavlink.MAVLink_param_set_message(tgt, 1, name, draw(floats), draw(u8))
    if kind == 3:
        return mavlink.MAVLink_param_request_read_message(
            tgt, 1, b"MPC_THR_HOVER", draw(st.integers(-32768, 32767))
        )
    if kind == 4:
        return mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3)
    if kind == 5:
        payload = draw(st.lists(u8, min_size=251, max_size=251))
        return mavlink.MAVLink_file_transfer_protocol_message(0, tgt, 1, payload)
    if kind == 6:
        return mavlink.MAVLink_ping_message(draw(st.integers(0, 2**63)), draw(u8), tgt, 0)
    if kind == 7:
        return mavlink.MAVLink_timesync_message(draw(st.integers(0, 2**62)), 0)
    if kind == 8:
        return mavlink.MAVLink_command_int_message(
            tgt, 1, 0, 192, 0, 0, *[draw(floats) for _ in range(4)], 0, 0, draw(floats)
        )
    return mavlink.MAVLink_mission_request_list_message(tgt, 1, 0)


@dataclass
class Sample:
    datagram: bytes
    intact: bool  # one unmodified frame
    signed_ok: bool  # MAVLink 2 signed with the right key


@st.composite
def datagrams(draw: st.DrawFn) -> Sample:
    if draw(st.integers(0, 9)) == 0:
        return Sample(draw(st.binary(max_size=600)), False, False)
    msg = draw(messages())
    src = draw(st.sampled_from([255, 250, 1, 101]))
    mav = mavlink.MAVLink(None, src, draw(u8))
    mav.seq = draw(u8)
    how = draw(st.sampled_from(["v1", "v2", "signed", "wrong_key"]))
    frame = bytes(msg.pack(mav, force_mavlink1=how == "v1"))
    if how == "signed":
        frame = SIGNER.sign_frame(frame)
    elif how == "wrong_key":
        frame = WRONG.sign_frame(frame)
    data = bytearray(frame)
    mutations = draw(st.lists(st.integers(0, 7), max_size=3))
    for m in mutations:
        if not data:
            break
        i = draw(st.integers(0, len(data) - 1))
        if m == 0:
            data[i] ^= 1 << draw(st.integers(0, 7))
        elif m == 1:
            del data[i:]
        elif m == 2:
            data[1 % len(data)] = draw(u8)  # the length byte
        elif m == 3 and len(data) > 9 and data[0] == 0xFD:
            data[7:10] = draw(st.binary(min_size=3, max_size=3))  # the message id
        elif m == 4:
            data[i:i] = draw(st.binary(min_size=1, max_size=8))
        elif m == 5:
            del data[i]
        elif m == 6:
            data += bytes(frame)  # two frames in one datagram (the second a replay)
        elif m == 7:
            data[2 % len(data)] = draw(u8)  # incompat flags
    return Sample(bytes(data), not mutations, how == "signed")


# ------------------------------------------------------------ the property
@settings(
    max_examples=250,
    deadline=None,
    derandomize=True,
    database=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)
@given(sample=datagrams())
def test_fuzzed_datagrams_never_hurt_and_counters_add_up(
    running: RunningMock, sample: Sample
) -> None:
    before = running.call(running._snapshot)
    c = running.send(sample.datagram)
    assert c["alive"]
    assert c["handler_errors"] == 0 and c["dispatch_errors"] == 0 and c["step_errors"] == 0
    parts = ("datagrams_accepted", "datagrams_ignored", "datagrams_bad", "datagrams_lost")
    assert c["datagrams_rx"] == sum(c[k] for k in parts)
    delta = {k: c[k] - before[k] for k in parts}
    assert sum(delta.values()) == 1  # this datagram, counted exactly once
    signing = c["signing"]
    if sample.intact and not delta["datagrams_lost"]:
        must_accept = signing is None or sample.signed_ok
        assert delta["datagrams_accepted" if must_accept else "datagrams_ignored"] == 1
    if signing is not None:
        rejected = c["unsigned"] + c["bad_signature"] + c["replayed"]
        assert sum(signing.values()) == c["messages_rx"] + rejected
        assert signing["accepted"] == c["messages_rx"]


def test_after_the_fuzzing_the_mock_still_answers(running: RunningMock) -> None:
    """Runs after the property (same module fixture): a fresh valid request is answered."""
    c = running.call(running._snapshot)
    # The fuzzing reached every outcome, so the property above was not vacuous.
    # (Thresholds with room: with signing and loss on, few random frames are intact,
    # correctly signed and not lost; how many depends on timing, not on the seed alone.)
    assert c["datagrams_accepted"] >= 3 and c["datagrams_bad"] > 10
    assert c["datagrams_ignored"] > 0
    assert c["bad_crc"] > 0 and c["garbage"] > 0 and c["truncated"] > 0
    if running.call(lambda: running.sitl is not None and running.sitl.faults is not None):
        assert c["datagrams_lost"] > 0
    assert c["messages_rx"] >= 3
    if c["signing"] is not None:
        assert min(c["unsigned"], c["bad_signature"]) > 0
        # Whether the fuzzer's duplicated frames survive intact (and are not lost by the
        # lossy variant) is chance; the replay rule is probed with one deliberate replay.
        probe = SIGNER.sign_frame(
            bytes(mavlink.MAVLink_ping_message(1, 7, 0, 0).pack(mavlink.MAVLink(None, 254, 190)))
        )
        for _ in range(10):  # the lossy variant drops a fifth of the datagrams
            running.send(probe)
            c = running.call(running._snapshot)
            if c["replayed"] > 0:
                break
        assert c["replayed"] > 0
    msg = mavlink.MAVLink_command_long_message(2, 1, 31010, 0, 0, 0, 0, 0, 0, 0, 0)
    frame = bytes(msg.pack(mavlink.MAVLink(None, 254, 190)))
    if running.call(lambda: running.sitl is not None and running.sitl.signing is not None):
        frame = SIGNER.sign_frame(frame)
    # A fresh socket: the fuzzing one is a peer whose buffer is full of telemetry.
    # Retried: the lossy mock loses a fifth of the requests and of the answers.
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.settimeout(0.5)
        for _ in range(20):
            if frame[2] & 1:
                frame = SIGNER.sign_frame(frame)  # a fresh timestamp: not a replay
            sock.sendto(frame, running.addr)
            deadline = time.monotonic() + 0.5
            with contextlib.suppress(TimeoutError):
                while time.monotonic() < deadline:
                    data, _ = sock.recvfrom(4096)
                    for m in mavlink.MAVLink(None).parse_buffer(data) or []:
                        if m.get_type() == "COMMAND_ACK" and m.get_srcSystem() == 2:
                            assert m.command == 31010
                            assert m.result == mavlink.MAV_RESULT_UNSUPPORTED
                            return
    raise AssertionError("no answer after fuzzing")
