"""Start-up as the autopilots need it: streams requested, the boot wait, parameters.

Against the mock (real UDP on loopback, lockstep clock) in both autopilot profiles, with
its pursuers sending nothing but heartbeats until asked (``streams="on-request"``, as a
stock ArduPilot does) and an EKF that boots, or never answers, or never has a position;
and against a scripted ArduPilot on a pymavlink socket that refuses SET_MESSAGE_INTERVAL
(the bridge falls back on REQUEST_DATA_STREAM) or never gets an EKF position.
"""

from __future__ import annotations

import asyncio
import contextlib
import socket
from typing import Any, ClassVar

import pytest
import torch
from conftest import LOCKSTEP
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from policy.registry import resolve_policy
from swarmcore.clock import ScaledClock
from swarmcore.frames import enu_to_geodetic
from swarmcore.scenario import Scenario, load_scenario
from swarmctl.bridge import Bridge
from swarmctl.embedded import fly_embedded
from swarmctl.engagement import EngagementConfig
from swarmctl.engagement.lifecycle import Engagement
from swarmctl.engagement.startup import estimator_lacks
from swarmctl.errors import EngagementError
from swarmctl.streams import MAV_DATA_STREAM_POSITION

torch.set_num_threads(1)
#: a stock vehicle: only heartbeats until the bridge asks; its EKF has a position after 5 s
COLD = {"streams": "on-request", "ekf_boot_s": 5.0}


def _short(max_time_s: float = 4.0) -> Scenario:
    sc = load_scenario("3v1-fan")
    return sc.model_copy(update={"timing": sc.timing.model_copy(update={"max_time_s": max_time_s})})


@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
async def test_streams_are_requested_and_their_rates_recorded(autopilot: str) -> None:
    sc = _short()
    result = await fly_embedded(
        sc,
        resolve_policy("heuristic", sc),
        seed=1,
        speedup=LOCKSTEP,
        autopilot=autopilot,  # type: ignore[arg-type]
        mock_options=COLD,
    )
    assert result.outcome == "timeout", (result.reason, result.events)
    for sysid in ("1", "2", "3"):
        got = result.streams[sysid]
        for name in ("GLOBAL_POSITION_INT", "ATTITUDE"):
            st = got[name]
            assert st["via"] == "SET_MESSAGE_INTERVAL" and st["result"] == "accepted", st
            assert st["requested_hz"] == 10.0 and st["met"], st
            assert st["measured_hz"] == pytest.approx(10.0, rel=0.1)
        # Asked at the first heartbeat, before the EKF has a home: the mock refuses then.
        assert got["home_position"] in ("accepted", "DENIED")
    kinds = [e.kind for e in result.events]
    assert kinds.index("discovered") < kinds.index("ready") < kinds.index("engaged")
    ready = next(e for e in result.events if e.kind == "ready")
    assert 4.0 <= ready.t_run_s <= 8.0, ready  # the EKF's 5 s boot, on the vehicles' clock
    # The parameters that matter, read and shown: the hover thrust of each pursuer.
    params = [e.text for e in result.events if e.kind == "param" and e.sysid == 1]
    want = "MPC_THR_HOVER" if autopilot == "px4" else "MOT_THST_HOVER"
    assert any(want in t for t in params), params
    # Every event is stamped with the time since the start; engagement time from 0.
    runs = [e.t_run_s for e in result.events]
    assert runs == sorted(runs) and runs[-1] > runs[0] > 0.0
    engaged = next(e for e in result.events if e.kind == "engaged")
    assert engaged.t_s == 0.0 and engaged.t_run_s > 0.0


async def test_a_target_that_never_answers_ends_the_startup_naming_it() -> None:
    """The mock's evader answers no command: with its streams off it never sends a
    position. The boot wait names it and what it lacks; no pursuer is switched or armed."""
    sc = _short()
    seen: dict[str, Any] = {}

    def start(bridge: Any, sitl: Any) -> None:
        seen["sitl"] = sitl

    result = await fly_embedded(
        sc,
        resolve_policy("heuristic", sc),
        seed=1,
        speedup=LOCKSTEP,
        config=EngagementConfig(position_timeout_s=25.0),
        mock_options={
            "streams": "on-request",
            "ekf_boot_s": 0.0,
            "evader_rates_hz": {"GLOBAL_POSITION_INT": 0.0, "ATTITUDE": 0.0},
        },
        on_start=start,
    )
    assert result.outcome == "aborted"
    assert "[101] not ready after 25 s" in result.reason
    assert "GLOBAL_POSITION_INT: the stream request never answered" in result.reason
    assert "nothing was armed" in result.reason
    kinds = [e.kind for e in result.events]
    assert "booting" in kinds  # progress, naming the laggard
    assert all("101" in e.text for e in result.events if e.kind == "booting")
    assert not {"engaged", "armed", "mode-failed", "hold"} & set(kinds)
    assert result.held == []
    for sysid in (1, 2, 3):  # never switched: still in the mode they started in
        assert seen["sitl"].vehicle(sysid).mode.name != "OFFBOARD"
    assert result.streams["101"]["GLOBAL_POSITION_INT"]["result"] == "no ack"


def _deaf_to_stream_requests(vehicle: Any) -> None:
    """``vehicle`` (a mock pursuer) drops SET_MESSAGE_INTERVAL unanswered and ignores
    REQUEST_DATA_STREAM: a vehicle that never answers a stream request."""
    on_command = vehicle._dispatch["COMMAND_LONG"]

    def command(msg: Any, reply: Any, now_s: float) -> None:
        if msg.command != 511:
            on_command(msg, reply, now_s)

    vehicle._dispatch["COMMAND_LONG"] = command
    vehicle._dispatch.pop("REQUEST_DATA_STREAM", None)


async def _grounded_startup(
    autopilot: str, mock: dict[str, Any], on_start: Any = None
) -> tuple[Any, Any]:
    """A live take-off from the ground that the start-up must stop before arming."""
    sc = _short()
    seen: dict[str, Any] = {}

    def start(bridge: Any, sitl: Any) -> None:
        seen["sitl"] = sitl
        if on_start is not None:
            on_start(sitl)

    result = await fly_embedded(
        sc,
        resolve_policy("heuristic", sc),
        seed=1,
        speedup=LOCKSTEP,
        autopilot=autopilot,  # type: ignore[arg-type]
        grounded=True,
        config=EngagementConfig(position_timeout_s=20.0, takeoff=True, allow_arm=True),
        mock_options=mock,
        on_start=start,
    )
    sitl = seen["sitl"]
    assert result.outcome == "aborted", result.reason
    assert "nothing was armed" in result.reason
    kinds = {e.kind for e in result.events}
    assert not {"armed", "takeoff", "engaged"} & kinds, kinds
    initial = sitl.profile.initial_mode
    for v in sitl.pursuers:  # the mock's own state: disarmed, in the mode it booted in
        assert not v.armed and v.mode.name == initial, (v.system_id, v.mode.name)
        assert v.counters.takeoffs == 0
    return result, sitl


@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
async def test_a_pursuer_that_never_answers_a_stream_request_stops_the_startup(
    autopilot: str,
) -> None:
    result, _ = await _grounded_startup(
        autopilot,
        {"streams": "on-request", "ekf_boot_s": 0.0},
        lambda sitl: _deaf_to_stream_requests(sitl.vehicle(2)),
    )
    assert "vehicle(s) [2] not ready after 20 s" in result.reason, result.reason
    fallback = ", nothing after REQUEST_DATA_STREAM either" if autopilot == "ardupilot" else ""
    want = f"GLOBAL_POSITION_INT: the stream request never answered{fallback}"
    assert want in result.reason, result.reason
    st = result.streams["2"]["GLOBAL_POSITION_INT"]
    assert st["result"] == "no ack" and st["measured_hz"] == 0.0 and not st["met"], st
    assert result.streams["1"]["GLOBAL_POSITION_INT"]["met"]  # the others were fine


@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
async def test_a_pursuer_whose_ekf_never_has_a_position_stops_the_startup(
    autopilot: str,
) -> None:
    result, _ = await _grounded_startup(autopilot, {"streams": "on-request", "ekf_boot_s": 600.0})
    assert "vehicle(s) [1, 2, 3] not ready after 20 s" in result.reason, result.reason
    assert "1: a position (GLOBAL_POSITION_INT" in result.reason
    if autopilot == "ardupilot":  # EKF_STATUS_REPORT says why
        assert "an EKF position (flags" in result.reason
        assert "no absolute horizontal position" in result.reason
    booting = [e for e in result.events if e.kind == "booting"]
    assert booting and "[1, 2, 3]" in booting[0].text  # progress names the laggards


def test_estimator_flags_name_what_is_missing() -> None:
    ok = 1 | 2 | 4 | 8 | 16 | 32
    assert estimator_lacks(ok) == []
    assert estimator_lacks(ok & ~16) == ["no absolute horizontal position"]
    assert estimator_lacks(ok | 128) == ["constant-position mode"]
    assert "uninitialised / GPS glitch" in estimator_lacks(1024)
    # A stock PX4 (main of 2026-08, SIH) on the ground, GNSS fused and ready to arm: at
    # rest its EKF2 reports constant-position mode beside every position bit.
    assert estimator_lacks(0x03FF) == []
    # ArduPilot's EKF3 aligning: constant position without a predicted absolute one.
    assert estimator_lacks(1 | 4 | 32 | 128) == [
        "no horizontal velocity", "no absolute horizontal position", "constant-position mode"
    ]


# ---------------------------------------------------------------- a scripted ArduPilot
SC = load_scenario("3v1-fan")


class OldArduPilot:
    """Pursuer 1 as an ArduPilot that refuses SET_MESSAGE_INTERVAL: positions only after
    REQUEST_DATA_STREAM(POSITION), EKF_STATUS_REPORT with ``ekf_flags`` at 2 Hz, a home
    on request; target 101 streams on its own."""

    def __init__(self, dest: Any, clock: ScaledClock, ekf_flags: int) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.setblocking(False)
        self.dest = dest
        self.clock = clock
        self.ekf_flags = ekf_flags
        self.enc = {s: mavlink2.MAVLink(None, srcSystem=s, srcComponent=1) for s in (1, 101)}
        self.position_hz = 0.0
        self.requests: list[tuple[str, int]] = []
        self.commands: list[int] = []

    def send(self, sysid: int, msg: Any) -> None:
        enc = self.enc[sysid]
        with contextlib.suppress(OSError):
            self.sock.sendto(bytes(msg.pack(enc)), self.dest)
        enc.seq = (enc.seq + 1) % 256

    def position(self, sysid: int) -> Any:
        lat, lon, alt = enu_to_geodetic(10.0 * sysid, 0.0, 100.0, SC.origin)
        return self.enc[sysid].global_position_int_encode(
            0, round(lat * 1e7), round(lon * 1e7), round(alt * 1e3), 0, 0, 0, 0, 0
        )

    async def run(self) -> None:
        loop = asyncio.get_running_loop()
        parser = mavlink2.MAVLink(None)
        t = 0
        while True:
            if t % 10 == 0:
                for s in (1, 101):  # ArduPilot (3), a quadrotor (2), GUIDED, armed
                    self.send(s, self.enc[s].heartbeat_encode(2, 3, 128 | 1, 4, 4))
            if t % 5 == 0:
                self.send(1, self.enc[1].ekf_status_report_encode(self.ekf_flags, 0, 0, 0, 0, 0))
            self.send(101, self.position(101))
            if self.position_hz > 0:
                self.send(1, self.position(1))
            t += 1
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout(self.clock.wall_delay(0.1)):
                    data = await loop.sock_recv(self.sock, 4096)
                    for m in parser.parse_buffer(data) or []:
                        self.handle(m)

    #: parameters under their pre-2025 names only (ANGLE_MAX, centi-degrees)
    PARAMS: ClassVar[dict[str, float]] = {"MOT_THST_HOVER": 0.35, "ANGLE_MAX": 3000.0}

    def handle(self, m: Any) -> None:
        if m.get_type() == "PARAM_REQUEST_READ" and m.target_system == 1:
            name = m.param_id.rstrip("\x00") if isinstance(m.param_id, str) else m.param_id
            if name in self.PARAMS:  # an unknown name: silence, as ArduPilot does
                enc = self.enc[1]
                self.send(1, enc.param_value_encode(name.encode(), self.PARAMS[name], 9, 2, 0))
        elif m.get_type() == "REQUEST_DATA_STREAM" and m.target_system == 1:
            self.requests.append(("REQUEST_DATA_STREAM", m.req_stream_id))
            if m.req_stream_id == MAV_DATA_STREAM_POSITION and m.start_stop:
                self.position_hz = float(m.req_message_rate)
        elif m.get_type() == "COMMAND_LONG" and m.target_system == 1:
            self.commands.append(m.command)
            if m.command == 511:
                self.requests.append(("SET_MESSAGE_INTERVAL", int(m.param1)))
                result = 3  # MAV_RESULT_UNSUPPORTED: an old build
            elif m.command == 512 and int(m.param1) == 242:
                result = 0
                self.send(
                    1,
                    self.enc[1].home_position_encode(
                        0, 0, 0, 0.0, 0.0, 0.0, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0
                    ),
                )
            else:
                result = 4  # MAV_RESULT_FAILED: this script does not fly
            self.send(1, self.enc[1].command_ack_encode(m.command, result))


async def _startup(
    ekf_flags: int, timeout_s: float, *, params: bool = False
) -> tuple[Engagement, OldArduPilot, Any]:
    clock = ScaledClock(2.0)
    bridge = Bridge(
        SC,
        ["udpin:127.0.0.1:0"],
        resolve_policy("heuristic", SC),
        clock=clock,
        pursuer_ids=[1],
        target_ids=[101],
    )
    async with bridge:
        fake = OldArduPilot(bridge.links[0].local_address, clock, ekf_flags)
        task = asyncio.create_task(fake.run())
        eng = Engagement(bridge, EngagementConfig(position_timeout_s=timeout_s), None)
        error = None
        try:
            await eng.discover()
            if params:
                await eng.startup.read_parameters()
        except EngagementError as exc:
            error = exc
        finally:
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await task
            fake.sock.close()
        eng.b.streams.measure()
        return eng, fake, error


async def test_refused_message_interval_falls_back_on_request_data_stream() -> None:
    ekf_ok = 1 | 2 | 4 | 8 | 16 | 32
    eng, fake, error = await _startup(ekf_ok, 30.0)
    assert error is None
    asked = [r for r in fake.requests if r[0] == "SET_MESSAGE_INTERVAL"]
    assert (("SET_MESSAGE_INTERVAL", 33)) in asked  # first the modern request
    assert ("REQUEST_DATA_STREAM", MAV_DATA_STREAM_POSITION) in fake.requests
    assert fake.position_hz == 10.0
    st = eng.b.streams.summary()["1"]["GLOBAL_POSITION_INT"]
    assert st["result"] == "UNSUPPORTED" and st["via"] == "REQUEST_DATA_STREAM"
    assert [e.kind for e in eng.result.events][-1] == "ready"


async def test_no_ekf_position_ends_the_startup_naming_what_it_lacks() -> None:
    no_abs = 1 | 2 | 4 | 8 | 128  # attitude, velocity, relative position only
    _, fake, error = await _startup(no_abs, 4.0)
    assert error is not None
    text = str(error)
    assert "[1] not ready after 4 s" in text and "an EKF position (flags 0x008f" in text
    assert "no absolute horizontal position" in text and "constant-position mode" in text
    assert 400 not in fake.commands and 176 not in fake.commands  # no arming, no mode


async def test_renamed_parameters_resolve_and_the_tilt_limit_is_respected() -> None:
    """ATC_ANGLE_MAX (4.7) unanswered, ANGLE_MAX (centi-degrees) answered: 30 deg; the
    controller then clips the commanded tilt to it (the scenario allows more)."""
    ekf_ok = 1 | 2 | 4 | 8 | 16 | 32
    eng, _, error = await _startup(ekf_ok, 30.0, params=True)
    assert error is None, error
    v = eng.reg.vehicles[1]
    assert v.hover_thrust == pytest.approx(0.35) and v.tilt_max_deg == pytest.approx(30.0)
    (shown,) = [e.text for e in eng.result.events if e.kind == "param"]
    assert "MOT_THST_HOVER 0.350" in shown and "ANGLE_MAX 3000 (tilt limit 30.0 deg)" in shown
    assert SC.pursuer.tilt_max_deg > 30.0
    assert eng.ctl.tilt_limit_deg(1) == pytest.approx(30.0)


async def test_a_stream_that_stops_is_asked_for_again() -> None:
    """Another ground station turns pursuer 2's positions off mid-engagement: the
    stream manager measures it short and asks again; the pursuer rejoins the team."""
    sc = _short(max_time_s=14.0)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    enc = mavlink2.MAVLink(None, srcSystem=250, srcComponent=190)

    async def start(bridge: Any, sitl: Any) -> None:
        async def later() -> None:
            while not bridge.controller.engaged:
                await bridge.clock.sleep(0.1)
            await bridge.clock.sleep(1.0)
            msg = enc.command_long_encode(2, 1, 511, 0, 33.0, -1.0, 0, 0, 0, 0, 0)
            sock.sendto(bytes(msg.pack(enc)), ("127.0.0.1", sitl.gcs_local_port))

        asyncio.get_running_loop().create_task(later())

    try:
        result = await fly_embedded(
            sc, resolve_policy("heuristic", sc), seed=2, speedup=LOCKSTEP, on_start=start
        )
    finally:
        sock.close()
    kinds = [(e.kind, e.sysid) for e in result.events]
    assert ("stale", 2) in kinds and ("rejoined", 2) in kinds, kinds
    assert kinds.index(("stale", 2)) < kinds.index(("rejoined", 2))
    st = result.streams["2"]["GLOBAL_POSITION_INT"]
    assert st["requests"] == 2 and st["met"], st
    assert result.streams["1"]["GLOBAL_POSITION_INT"]["requests"] == 1
