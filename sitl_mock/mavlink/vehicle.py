"""One simulated MAVLink system: the protocol every simulated vehicle shares.

A vehicle answers the messages routed to it through a dispatch table keyed by message
type; a failing handler is counted and logged, never raised into the link. This module
holds what is the same for every autopilot: command plumbing (COMMAND_LONG / _INT, one
COMMAND_ACK each), the telemetry commands (REQUEST_MESSAGE, SET / GET_MESSAGE_INTERVAL),
the parameter protocol, PING, TIMESYNC, an empty mission and a file-less FTP. The
autopilot's state machine (modes, arming, take-off, setpoints, failsafes) is
:class:`~sitl_mock.mavlink.pursuer.PursuerVehicle`; what its controllers make of its
demands is ``physics``; the messages it streams are ``streams`` and ``telemetry``.

An evader (:class:`EvaderVehicle`) takes no commands and only publishes telemetry. All
times are simulated seconds.
"""

from __future__ import annotations

import logging
import math
from collections import Counter
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any, Literal

from sitl_mock.mavlink.dialect import Encoder, mavlink
from sitl_mock.mavlink.params import ParamStore
from sitl_mock.mavlink.streams import (
    Stream,
    StreamPolicy,
    get_message_interval,
    set_message_interval,
    streams_from_rates,
)
from sitl_mock.mavlink.telemetry import STREAMABLE, Snapshot, build_stream_message

__all__ = [
    "CommandResult",
    "EvaderVehicle",
    "Reply",
    "SimVehicle",
    "Stream",
    "VehicleCounters",
    "vehicle_totals",
]

log = logging.getLogger(__name__)

Reply = Callable[[mavlink.MAVLink_message], None]
# A command handler's answer: the MAV_RESULT and the messages that follow the ack.
CommandResult = tuple[int, list[mavlink.MAVLink_message]]

# Messages a GCS or MAVSDK sends routinely that need no answer: handled as no-ops.
_IGNORED = frozenset(
    {
        "HEARTBEAT",
        "REQUEST_DATA_STREAM",
        "SYSTEM_TIME",
        "COMMAND_ACK",
        "MANUAL_CONTROL",
        "RC_CHANNELS_OVERRIDE",
        "MISSION_ACK",
        "STATUSTEXT",
        "PARAM_VALUE",
        "GPS_RTCM_DATA",
    }
)


@dataclass
class VehicleCounters:
    handled: int = 0
    ignored: int = 0
    unhandled: Counter[str] = field(default_factory=Counter)
    handler_errors: int = 0
    commands: int = 0
    commands_rejected: int = 0
    setpoints: int = 0
    setpoints_invalid: int = 0
    failsafes: int = 0
    fault_refusals: int = 0  # mode changes refused by the refuse-modes fault
    takeoffs: int = 0
    takeoffs_refused: int = 0
    arms_refused: int = 0  # arming refused while the pre-flight checks (prearm_s) pend
    position_setpoints: int = 0


class SimVehicle:
    """The protocol part every simulated system shares."""

    kind: Literal["pursuer", "evader"]

    def __init__(
        self,
        system_id: int,
        index: int,
        stream_rates_hz: Mapping[int, float],
        policy: StreamPolicy = "always",
    ) -> None:
        self.system_id = system_id
        self.index = index  # position in the world's pursuer or evader tensors
        self.encoder = Encoder(system_id)
        self.outputs: list[Callable[[bytes], None]] = []
        self.counters = VehicleCounters()
        self.snapshot: Snapshot | None = None
        # What telemetry reports when it differs from the truth (a GPS glitch fault).
        self.reported: Snapshot | None = None
        self.streams: dict[int, Stream] = streams_from_rates(stream_rates_hz, policy)
        # Messages the mock could build that this vehicle's autopilot has no stream for,
        # and how it refuses a request for one (a profile sets both).
        self.unstreamable: frozenset[int] = frozenset()
        self.unknown_stream_result = mavlink.MAV_RESULT_DENIED
        self.t0_s = 0.0  # the clock's time at boot (time_boot_ms counts from here)
        self.params = ParamStore([], bytewise_ints=False)
        self._warned: set[str] = set()
        self._commands: dict[int, Callable[[list[float], float], CommandResult]] = {
            mavlink.MAV_CMD_REQUEST_MESSAGE: self._cmd_request_message,
            mavlink.MAV_CMD_SET_MESSAGE_INTERVAL: self._cmd_set_interval,
            mavlink.MAV_CMD_GET_MESSAGE_INTERVAL: self._cmd_get_interval,
        }
        self._dispatch: dict[str, Callable[[mavlink.MAVLink_message, Reply, float], None]] = {
            "COMMAND_LONG": self._on_command_long,
            "COMMAND_INT": self._on_command_int,
            "PARAM_REQUEST_LIST": self._on_param_request_list,
            "PARAM_REQUEST_READ": self._on_param_request_read,
            "PARAM_SET": self._on_param_set,
            "PING": self._on_ping,
            "TIMESYNC": self._on_timesync,
            "MISSION_REQUEST_LIST": self._on_mission_request_list,
            "FILE_TRANSFER_PROTOCOL": self._on_ftp,
        }

    # ------------------------------------------------------------ outgoing
    def emit(self, msg: mavlink.MAVLink_message) -> None:
        """Pack once, send on every link of this vehicle."""
        buf = self.encoder.pack(msg)
        for out in self.outputs:
            out(buf)

    def send_due(
        self, t_s: float, boot_s: float, factor: float, catchup_s: float, together: bool
    ) -> tuple[float, int]:
        """Send every stream message due at ``t_s`` (the clock's time; ``boot_s`` since
        boot), each in its own datagram or, ``together``, all but the heartbeat in one
        (several MAVLink frames back to back, as PX4 fills a UDP packet); ``factor``: the rate-drop
        fault's (streams but HEARTBEAT run that much slower). Returns when the next is
        due and how many slots a stall longer than ``catchup_s`` dropped."""
        wake = math.inf
        missed_total = 0
        frames: list[bytes] = []
        for s in self.streams.values():
            period = s.period_s
            if period is None:
                continue
            if factor != 1.0 and s.msg_id != mavlink.MAVLINK_MSG_ID_HEARTBEAT:
                period /= factor  # the rate-drop fault: fewer messages per second
            if s.next_due_s <= t_s:
                msg = self.stream_message(s.msg_id, boot_s)
                if msg is not None:
                    if together and s.msg_id != mavlink.MAVLINK_MSG_ID_HEARTBEAT:
                        frames.append(self.encoder.pack(msg))
                    else:
                        # A heartbeat goes alone, in order: what a ground station does
                        # on one (bind, wake its waiters) comes before the telemetry.
                        self._send_frames(frames)
                        self.emit(msg)
                    s.sent += 1
                s.next_due_s += period
                # Late by a little (the process was descheduled): catch up one message
                # per pass, keeping the average rate. Late by more than ``catchup_s``
                # (a stall): drop those slots, count them.
                if t_s - s.next_due_s > catchup_s:
                    missed = int((t_s - s.next_due_s) / period) + 1
                    missed_total += missed
                    s.next_due_s += missed * period
            wake = min(wake, s.next_due_s)
        self._send_frames(frames)
        return wake, missed_total

    def _send_frames(self, frames: list[bytes]) -> None:
        """``frames`` (emptied) in one datagram on every link of this vehicle."""
        if frames:
            buf = b"".join(frames)
            frames.clear()
            for out in self.outputs:
                out(buf)

    def heartbeat(self) -> mavlink.MAVLink_message:
        raise NotImplementedError

    def autopilot_version(self) -> mavlink.MAVLink_message | None:
        """AUTOPILOT_VERSION (None: this system is no autopilot)."""
        return None

    def stream_message(self, msg_id: int, t_s: float) -> mavlink.MAVLink_message | None:
        if msg_id == mavlink.MAVLINK_MSG_ID_HEARTBEAT:
            return self.heartbeat()
        snap = self.reported or self.snapshot
        if snap is None:
            return None
        return build_stream_message(msg_id, snap, t_s)

    def replier(self, send_to: Callable[[bytes, Any], None], addr: Any) -> Reply:
        """Replies go back on the link the request came in on, to the address it came
        from (``send_to`` the link's)."""

        def reply(msg: mavlink.MAVLink_message) -> None:
            send_to(self.encoder.pack(msg), addr)

        return reply

    def update_landed(self, up_m: float, speed_m_s: float) -> bool:
        """The land detector after a world step (a pursuer's; anything else never lands)."""
        return False

    # ------------------------------------------------------------ incoming
    def handle(self, msg: mavlink.MAVLink_message, reply: Reply, now_s: float) -> None:
        """Dispatch one message addressed to this system; a failing handler is counted
        and logged, never raised into the link."""
        name = msg.get_type()
        handler = self._dispatch.get(name)
        if handler is None:
            if name in _IGNORED:
                self.counters.ignored += 1
            else:
                self.counters.unhandled[name] += 1
                if name not in self._warned:
                    self._warned.add(name)
                    log.info("system %d ignores %s (not emulated)", self.system_id, name)
            return
        try:
            handler(msg, reply, now_s)
            self.counters.handled += 1
        except Exception:
            self.counters.handler_errors += 1
            log.exception("system %d: handler for %s failed", self.system_id, name)

    # ------------------------------------------------------------ commands
    def _on_command_long(self, msg: mavlink.MAVLink_message, reply: Reply, now_s: float) -> None:
        if msg.target_component not in (0, mavlink.MAV_COMP_ID_AUTOPILOT1):
            self.counters.ignored += 1
            return
        params = [
            msg.param1,
            msg.param2,
            msg.param3,
            msg.param4,
            msg.param5,
            msg.param6,
            msg.param7,
        ]
        self._command(msg, msg.command, params, reply, now_s)

    def _on_command_int(self, msg: mavlink.MAVLink_message, reply: Reply, now_s: float) -> None:
        if msg.target_component not in (0, mavlink.MAV_COMP_ID_AUTOPILOT1):
            self.counters.ignored += 1
            return
        params = [msg.param1, msg.param2, msg.param3, msg.param4, float(msg.x), float(msg.y), msg.z]
        self._command(msg, msg.command, params, reply, now_s)

    def _command(
        self,
        msg: mavlink.MAVLink_message,
        command: int,
        params: list[float],
        reply: Reply,
        now_s: float,
    ) -> None:
        self.counters.commands += 1
        handler = self._commands.get(command)
        followups: list[mavlink.MAVLink_message] = []
        if handler is None:
            result = mavlink.MAV_RESULT_UNSUPPORTED
        else:
            result, followups = handler(params, now_s)
        if result != mavlink.MAV_RESULT_ACCEPTED:
            self.counters.commands_rejected += 1
        reply(
            mavlink.MAVLink_command_ack_message(
                command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent()
            )
        )
        for extra in followups:
            reply(extra)

    # ------------------------------------------------------------ telemetry commands
    def _one_shot(self, msg_id: int, now_s: float) -> mavlink.MAVLink_message | None:
        if msg_id == mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            return self.autopilot_version()
        if msg_id == mavlink.MAVLINK_MSG_ID_HEARTBEAT or (
            msg_id in STREAMABLE and msg_id not in self.unstreamable
        ):
            return self.stream_message(msg_id, now_s - self.t0_s)
        return None

    def _cmd_request_message(self, p: list[float], now_s: float) -> CommandResult:
        if not math.isfinite(p[0]) or p[0] < 0 or p[0] != int(p[0]):
            return mavlink.MAV_RESULT_DENIED, []
        msg = self._one_shot(int(p[0]), now_s)
        if msg is None:
            return mavlink.MAV_RESULT_DENIED, []
        return mavlink.MAV_RESULT_ACCEPTED, [msg]

    def _cmd_set_interval(self, p: list[float], now_s: float) -> CommandResult:
        if math.isfinite(p[0]) and int(p[0]) in self.unstreamable:
            return self.unknown_stream_result, []
        return set_message_interval(self.streams, p[0], p[1], now_s), []

    def _cmd_get_interval(self, p: list[float], now_s: float) -> CommandResult:
        if not (math.isfinite(p[0]) and 0 <= p[0] <= 0xFFFF):
            return mavlink.MAV_RESULT_DENIED, []  # MESSAGE_INTERVAL carries a uint16 id
        interval = get_message_interval(self.streams, int(p[0]))
        return mavlink.MAV_RESULT_ACCEPTED, [
            mavlink.MAVLink_message_interval_message(int(p[0]), interval)
        ]

    # ------------------------------------------------------------ parameters
    def _param_value(self, name: str) -> mavlink.MAVLink_message:
        value, ptype = self.params.encode_wire(name)
        return mavlink.MAVLink_param_value_message(
            name.encode(), value, ptype, len(self.params), self.params.index_of(name)
        )

    def _on_param_request_list(
        self, msg: mavlink.MAVLink_message, reply: Reply, now_s: float
    ) -> None:
        for name in self.params.names():
            reply(self._param_value(name))

    def _on_param_request_read(
        self, msg: mavlink.MAVLink_message, reply: Reply, now_s: float
    ) -> None:
        name = (
            _param_name(msg.param_id)
            if msg.param_index < 0
            else self.params.name_at(msg.param_index)
        )
        if name is not None and name in self.params:
            reply(self._param_value(name))
        else:
            self.counters.unhandled["PARAM_REQUEST_READ(unknown)"] += 1

    def _on_param_set(self, msg: mavlink.MAVLink_message, reply: Reply, now_s: float) -> None:
        name = _param_name(msg.param_id)
        if name not in self.params:
            self.counters.unhandled["PARAM_SET(unknown)"] += 1
            return
        value = self.params.decode_wire(name, float(msg.param_value), int(msg.param_type))
        if value is not None:
            self.params.set(name, value)
        reply(self._param_value(name))  # the value now held: unchanged when refused

    # ------------------------------------------------------------ misc protocol
    def _on_ping(self, msg: mavlink.MAVLink_message, reply: Reply, now_s: float) -> None:
        if msg.target_system != 0:
            return  # a response to someone's ping, not a request
        reply(
            mavlink.MAVLink_ping_message(
                msg.time_usec, msg.seq, msg.get_srcSystem(), msg.get_srcComponent()
            )
        )

    def _on_timesync(self, msg: mavlink.MAVLink_message, reply: Reply, now_s: float) -> None:
        if msg.tc1 == 0:
            reply(mavlink.MAVLink_timesync_message(int(now_s * 1e9), msg.ts1))

    def _on_mission_request_list(
        self, msg: mavlink.MAVLink_message, reply: Reply, now_s: float
    ) -> None:
        mission_type = getattr(msg, "mission_type", 0)
        reply(
            mavlink.MAVLink_mission_count_message(
                msg.get_srcSystem(), msg.get_srcComponent(), 0, mission_type
            )
        )

    def _on_ftp(self, msg: mavlink.MAVLink_message, reply: Reply, now_s: float) -> None:
        payload = bytes(msg.payload)
        if len(payload) < 12:
            self.counters.unhandled["FILE_TRANSFER_PROTOCOL(short)"] += 1
            return
        seq = payload[0] | payload[1] << 8
        opcode = payload[3]
        # No file system: NAK everything. Opens and listings get FileNotFound (10), so
        # MAVProxy falls back to the ordinary parameter protocol; the rest Fail (1).
        err = 10 if opcode in (3, 4, 6, 11) else 1
        out = bytearray(251)
        out[0], out[1] = (seq + 1) & 0xFF, ((seq + 1) >> 8) & 0xFF
        out[2] = payload[2]
        out[3] = 129  # NAK
        out[4] = 1
        out[5] = opcode
        out[12] = err
        reply(
            mavlink.MAVLink_file_transfer_protocol_message(
                0, msg.get_srcSystem(), msg.get_srcComponent(), list(out)
            )
        )


class EvaderVehicle(SimVehicle):
    """An intruder: it flies the world's evasion strategy and only publishes telemetry.

    Its heartbeat says MAV_AUTOPILOT_INVALID (a tracked target, not an autopilot), so a
    client looking for "the first autopilot" never picks an evader.
    """

    kind = "evader"

    def handle(self, msg: mavlink.MAVLink_message, reply: Reply, now_s: float) -> None:
        # A target takes no commands: everything sent to it is ignored, by design.
        self.counters.ignored += 1

    def heartbeat(self) -> mavlink.MAVLink_message:
        return mavlink.MAVLink_heartbeat_message(
            mavlink.MAV_TYPE_QUADROTOR,
            mavlink.MAV_AUTOPILOT_INVALID,
            0,
            0,
            mavlink.MAV_STATE_ACTIVE,
            3,
        )


def vehicle_totals(vehicles: list[SimVehicle]) -> dict[str, Any]:
    """Every vehicle's counters summed (``unhandled`` by message name)."""
    unhandled: Counter[str] = Counter()
    for v in vehicles:
        unhandled.update(v.counters.unhandled)
    names = ("handler_errors", "commands", "commands_rejected", "setpoints")
    out: dict[str, Any] = {"unhandled": dict(unhandled)}
    for name in (*names, "setpoints_invalid", "failsafes", "fault_refusals"):
        out[name] = sum(getattr(v.counters, name) for v in vehicles)
    return out


def _param_name(raw: bytes | str) -> str:
    if isinstance(raw, bytes):
        raw = raw.decode("ascii", errors="replace")
    return raw.split("\x00", 1)[0]
