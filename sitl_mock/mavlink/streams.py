"""A vehicle's telemetry streams: which messages it sends unasked, and at what rate.

Each stream is one message id with a period in simulated seconds (None: off) and its
own absolute schedule (``next_due_s``); the runner sends what is due. A ground station
changes a period with MAV_CMD_SET_MESSAGE_INTERVAL (param1 the message id, param2 the
interval in microseconds: -1 stops the stream, 0 restores the autopilot's default) and
reads it with MAV_CMD_GET_MESSAGE_INTERVAL, as both PX4 and ArduPilot implement them.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

from sitl_mock.mavlink.dialect import mavlink
from sitl_mock.mavlink.errors import SitlConfigError
from sitl_mock.mavlink.telemetry import STREAMABLE

__all__ = [
    "MAX_STREAM_HZ",
    "Stream",
    "get_message_interval",
    "rates_by_id",
    "set_message_interval",
    "streams_from_rates",
]

MAX_STREAM_HZ = 100.0


@dataclass
class Stream:
    """A periodic message: ``period_s`` None when off; ``next_due_s`` simulated."""

    msg_id: int
    default_period_s: float | None
    period_s: float | None
    next_due_s: float = 0.0
    sent: int = 0


def streams_from_rates(rates_hz: Mapping[int, float]) -> dict[int, Stream]:
    """One stream per message id at its rate (0 Hz: known, but off by default)."""
    out: dict[int, Stream] = {}
    for msg_id, hz in rates_hz.items():
        period = 1.0 / hz if hz > 0 else None
        out[msg_id] = Stream(msg_id, period, period)
    return out


def set_message_interval(
    streams: dict[int, Stream], msg_id_f: float, interval_us: float, now_s: float
) -> int:
    """MAV_CMD_SET_MESSAGE_INTERVAL on ``streams``; returns the MAV_RESULT."""
    if not (math.isfinite(msg_id_f) and math.isfinite(interval_us)) or interval_us < -1:
        return mavlink.MAV_RESULT_DENIED
    msg_id = int(msg_id_f)
    stream = streams.get(msg_id)
    if stream is None:
        if msg_id not in STREAMABLE:
            return mavlink.MAV_RESULT_DENIED
        stream = streams[msg_id] = Stream(msg_id, None, None)
    if interval_us == -1:
        stream.period_s = None
    elif interval_us == 0:
        stream.period_s = stream.default_period_s
    else:
        stream.period_s = max(interval_us * 1e-6, 1.0 / MAX_STREAM_HZ)
    stream.next_due_s = now_s
    return mavlink.MAV_RESULT_ACCEPTED


def get_message_interval(streams: Mapping[int, Stream], msg_id: int) -> int:
    """The interval MESSAGE_INTERVAL reports for ``msg_id``: microseconds, -1 when off."""
    stream = streams.get(msg_id)
    return -1 if stream is None or stream.period_s is None else round(stream.period_s * 1e6)


def rates_by_id(names: Mapping[str, float], option: str) -> dict[int, float]:
    """Rates by message name -> by message id; a bad name or rate names ``option``."""
    out: dict[int, float] = {}
    for name, hz in names.items():
        msg_id = getattr(mavlink, f"MAVLINK_MSG_ID_{name}", None)
        if msg_id is None:
            raise SitlConfigError(option, name, "not a MAVLink message name")
        if not (math.isfinite(hz) and 0 <= hz <= 100):
            raise SitlConfigError(option, {name: hz}, "a rate must be between 0 and 100 Hz")
        out[msg_id] = float(hz)
    return out
