"""Telemetry streams requested as a ground station does: nothing is assumed to flow unasked.

A stock ArduPilot link carries only HEARTBEAT, STATUSTEXT and TIMESYNC until a ground
station asks for streams; PX4 streams on its own but at the rates of its link mode. So
on every vehicle's first heartbeat, and again whenever a stream's measured rate falls
short (below ``SHORT_FRACTION`` of the request over a ``window_s`` window, at most every
``retry_s``), the :class:`StreamManager` asks for each message the bridge needs:

- ``MAV_CMD_SET_MESSAGE_INTERVAL`` (COMMAND_LONG: param1 the message id, param2 the
  interval in microseconds), one message at a time with its COMMAND_ACK (PX4's
  ``MavlinkReceiver`` and ArduPilot's ``GCS_MAVLINK::handle_command_set_message_interval``
  both answer it);
- for ArduPilot, when that is refused or unanswered, ``REQUEST_DATA_STREAM`` for the
  message's stream group (no reply exists for it): ``MAV_DATA_STREAM_POSITION`` carries
  GLOBAL_POSITION_INT, ``EXTRA1`` ATTITUDE, ``EXTENDED_STATUS`` SYS_STATUS and ``EXTRA3``
  EKF_STATUS_REPORT (ArduPilot's ``STREAM_*_msgs`` tables in its ``GCS_Mavlink.cpp``);
- HOME_POSITION with ``MAV_CMD_REQUEST_MESSAGE`` on the first heartbeat, and again (up to
  ``MAX_REQUESTS`` in all) when the vehicle accepted but no HOME_POSITION arrived.

Stream-rate parameters (``SRn_*``, renamed ``MAVn_*`` in 2025 builds) are never relied on.
Every request and the rate measured for every message are in :meth:`StreamManager.summary`,
which the engagement puts in its result (``streams``).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
from dataclasses import dataclass, field
from typing import Any

from swarmcore.clock import Clock
from swarmctl.autopilots import ArduPilotCopter
from swarmctl.errors import CommandRejected, CommandTimeout
from swarmctl.protocol import CommandPolicy, send_command
from swarmctl.registry import Registry, Vehicle

__all__ = ["StreamManager", "StreamNeed", "needs_for"]

log = logging.getLogger(__name__)

MAV_CMD_SET_MESSAGE_INTERVAL = 511
MAV_CMD_REQUEST_MESSAGE = 512
MAV_DATA_STREAM_EXTENDED_STATUS = 2
MAV_DATA_STREAM_POSITION = 6
MAV_DATA_STREAM_EXTRA1 = 10
MAV_DATA_STREAM_EXTRA3 = 12
MSG_ID_HOME_POSITION = 242
#: a stream measured below this fraction of its request is short: ask again
SHORT_FRACTION = 0.7
#: requests per stream at most (an autopilot that lacks a message stays without it)
MAX_REQUESTS = 3


@dataclass(frozen=True)
class StreamNeed:
    """A message the bridge needs from a vehicle, at ``rate_hz`` (simulated)."""

    name: str
    msg_id: int
    rate_hz: float
    data_stream: int  # ArduPilot's REQUEST_DATA_STREAM group that carries it
    required: bool  # without it the vehicle cannot fly an engagement


def needs_for(v: Vehicle, control_hz: float) -> list[StreamNeed]:
    """What to ask of ``v``: positions and attitude at the control rate, status at 1-2 Hz;
    the estimator's report is EKF_STATUS_REPORT on ArduPilot, ESTIMATOR_STATUS on PX4."""
    out = [
        StreamNeed("GLOBAL_POSITION_INT", 33, control_hz, MAV_DATA_STREAM_POSITION, True),
        StreamNeed("ATTITUDE", 30, control_hz, MAV_DATA_STREAM_EXTRA1, True),
    ]
    if v.role == "pursuer":
        out += [
            StreamNeed("SYS_STATUS", 1, 1.0, MAV_DATA_STREAM_EXTENDED_STATUS, False),
            StreamNeed("EXTENDED_SYS_STATE", 245, 2.0, MAV_DATA_STREAM_EXTENDED_STATUS, False),
        ]
        if isinstance(v.autopilot, ArduPilotCopter):
            out.append(StreamNeed("EKF_STATUS_REPORT", 193, 2.0, MAV_DATA_STREAM_EXTRA3, False))
        else:
            out.append(StreamNeed("ESTIMATOR_STATUS", 230, 2.0, MAV_DATA_STREAM_EXTRA3, False))
    return out


@dataclass
class _StreamState:
    need: StreamNeed
    result: str = "not asked"  # accepted, DENIED, UNSUPPORTED..., no ack
    via: str = ""  # SET_MESSAGE_INTERVAL or REQUEST_DATA_STREAM
    requests: int = 0
    measured_hz: float | None = None


@dataclass
class _VehicleStreams:
    streams: dict[str, _StreamState] = field(default_factory=dict)
    home_result: str = "not asked"
    home_requests: int = 0
    last_request_s: float = -1e9
    window_start_s: float | None = None
    window_counts: dict[str, int] = field(default_factory=dict)
    task: asyncio.Task[None] | None = None


class StreamManager:
    """Requests and watches every bound vehicle's streams (one per :class:`Bridge`)."""

    def __init__(
        self,
        registry: Registry,
        clock: Clock,
        control_hz: float,
        *,
        policy: CommandPolicy | None = None,
        window_s: float = 2.0,
        retry_s: float = 5.0,
    ) -> None:
        self.registry = registry
        self.clock = clock
        self.control_hz = control_hz
        self.policy = policy or CommandPolicy()
        self.window_s = window_s
        self.retry_s = retry_s
        self.vehicles: dict[int, _VehicleStreams] = {}
        registry.bind_listeners.append(self._on_bind)

    # ------------------------------------------------------------------ requests
    def _on_bind(self, v: Vehicle) -> None:
        vs = self.vehicles.setdefault(v.sysid, _VehicleStreams())
        for need in needs_for(v, self.control_hz):
            vs.streams[need.name] = _StreamState(need)
        self._start(v, vs, home=v.role == "pursuer")

    def _start(self, v: Vehicle, vs: _VehicleStreams, *, home: bool = False) -> None:
        if vs.task is not None and not vs.task.done():
            return
        vs.last_request_s = self.clock.now()
        names = [
            n
            for n, st in vs.streams.items()
            if (st.measured_hz is None or self._short(st)) and st.requests < MAX_REQUESTS
        ]
        if not names and not home:
            return
        vs.task = asyncio.get_running_loop().create_task(
            self._request(v, vs, names, home), name=f"streams-{v.sysid}"
        )

    async def _request(self, v: Vehicle, vs: _VehicleStreams, names: list[str], home: bool) -> None:
        # Home first: the boot wait needs it, the streams may already flow.
        if home:
            vs.home_requests += 1
            try:
                await send_command(
                    self.registry,
                    v,
                    MAV_CMD_REQUEST_MESSAGE,
                    (float(MSG_ID_HOME_POSITION),),
                    policy=self.policy,
                )
                vs.home_result = "accepted"
            except CommandRejected as exc:
                vs.home_result = exc.result_name.removeprefix("MAV_RESULT_")
            except CommandTimeout:
                vs.home_result = "no ack"
        fallback: set[int] = set()
        for name in names:
            st = vs.streams[name]
            st.requests += 1
            interval_us = round(1e6 / st.need.rate_hz)
            try:
                await send_command(
                    self.registry,
                    v,
                    MAV_CMD_SET_MESSAGE_INTERVAL,
                    (float(st.need.msg_id), float(interval_us)),
                    policy=self.policy,
                )
                st.result, st.via = "accepted", "SET_MESSAGE_INTERVAL"
            except CommandRejected as exc:
                st.result = exc.result_name.removeprefix("MAV_RESULT_")
            except CommandTimeout:
                st.result = "no ack"
            if st.result != "accepted" and isinstance(v.autopilot, ArduPilotCopter):
                fallback.add(st.need.data_stream)
                st.via = "REQUEST_DATA_STREAM"
        for group in sorted(fallback):
            hz = max(st.need.rate_hz for st in vs.streams.values() if st.need.data_stream == group)
            v.send(v.link.mav.request_data_stream_encode(v.sysid, v.compid, group, round(hz), 1))

    # ------------------------------------------------------------------ watching
    @staticmethod
    def _short(st: _StreamState) -> bool:
        return st.measured_hz is not None and st.measured_hz < SHORT_FRACTION * st.need.rate_hz

    def measure(self) -> None:
        """Close the measuring window where it is due; re-request short streams."""
        now = self.clock.now()
        for sysid, vs in self.vehicles.items():
            v = self.registry.vehicles.get(sysid)
            if v is None:
                continue
            if self._home_lost(v, vs, now):
                # Accepted, yet no HOME_POSITION came (lost on the way): ask again.
                log.info("vehicle %d: no HOME_POSITION since it accepted: asking again", sysid)
                self._start(v, vs, home=True)
            if vs.window_start_s is None:
                vs.window_start_s, vs.window_counts = now, dict(v.counts)
                continue
            span = now - vs.window_start_s
            if span < self.window_s:
                continue
            for name, st in vs.streams.items():
                st.measured_hz = (v.counts.get(name, 0) - vs.window_counts.get(name, 0)) / span
            vs.window_start_s, vs.window_counts = now, dict(v.counts)
            short = [
                n for n, st in vs.streams.items() if self._short(st) and st.requests < MAX_REQUESTS
            ]
            if short and now - vs.last_request_s >= self.retry_s and not v.released:
                log.info("vehicle %d: streams short (%s): asking again", sysid, ", ".join(short))
                self._start(v, vs)

    def _home_lost(self, v: Vehicle, vs: _VehicleStreams, now: float) -> bool:
        return (
            vs.home_result == "accepted"
            and v.home is None
            and not v.released
            and vs.home_requests < MAX_REQUESTS
            and now - vs.last_request_s >= self.retry_s
        )

    async def run(self) -> None:
        """Measure every ``window_s / 2`` until cancelled (the bridge's task)."""
        while True:
            await self.clock.sleep(self.window_s / 2)
            self.measure()

    async def aclose(self) -> None:
        for vs in self.vehicles.values():
            if vs.task is not None:
                vs.task.cancel()
                with contextlib.suppress(asyncio.CancelledError, Exception):
                    await vs.task

    # ------------------------------------------------------------------ reading
    def measured_hz(self, sysid: int, name: str) -> float | None:
        vs = self.vehicles.get(sysid)
        st = vs.streams.get(name) if vs is not None else None
        return st.measured_hz if st is not None else None

    def lacking(self, sysid: int) -> list[str]:
        """The required streams of ``sysid`` that are not flowing once a measuring window
        has closed, each with how it was asked and what the vehicle answered."""
        vs = self.vehicles.get(sysid)
        if vs is None:
            return ["heartbeat"]
        return [
            f"{n}: {_answer(st)} (asked {st.need.rate_hz:g} Hz, {st.requests} time(s); "
            f"measured {st.measured_hz or 0.0:.1f} Hz)"
            for n, st in vs.streams.items()
            if st.need.required and st.measured_hz is not None and st.measured_hz <= 0.0
        ]

    def summary(self) -> dict[str, Any]:
        """Per vehicle, per message: requested and measured rate, how, and the answer."""
        return {
            str(sysid): {
                "home_position": vs.home_result,
                **{
                    n: {
                        "requested_hz": st.need.rate_hz,
                        "measured_hz": None if st.measured_hz is None else round(st.measured_hz, 2),
                        "result": st.result,
                        "via": st.via or None,
                        "requests": st.requests,
                        "met": st.measured_hz is not None and not self._short(st),
                    }
                    for n, st in vs.streams.items()
                },
            }
            for sysid, vs in sorted(self.vehicles.items())
        }


def _answer(st: _StreamState) -> str:
    """What became of a stream's request, in words (for the start-up's error)."""
    if st.result == "accepted":
        return "accepted, but nothing came"
    said = "never answered" if st.result == "no ack" else f"refused ({st.result})"
    if st.via == "REQUEST_DATA_STREAM":
        return f"the stream request {said}, nothing after REQUEST_DATA_STREAM either"
    return f"the stream request {said}"
