"""A vehicle's telemetry streams: which messages it sends unasked, and at what rate.

Each stream is one message id with a period in simulated seconds (None: off) and its
own absolute schedule (``next_due_s``); the runner sends what is due. A ground station
changes a period with MAV_CMD_SET_MESSAGE_INTERVAL (param1 the message id, param2 the
interval in microseconds: -1 stops the stream, 0 restores the autopilot's default) and
reads it with MAV_CMD_GET_MESSAGE_INTERVAL, as both PX4 and ArduPilot implement them.

What a vehicle sends unasked (:data:`StreamPolicy`): ``"always"`` streams the configured
rates from boot, as PX4 does on its links; ``"on-request"`` is a stock ArduCopter: only
HEARTBEAT until a ground station asks. ArduPilot also takes the older
REQUEST_DATA_STREAM, which sets a whole group of messages at once
(:data:`ARDUPILOT_STREAM_GROUPS`, from ArduPilot's
``libraries/GCS_MAVLink/GCS_MAVLink_Parameters.cpp``: the groups, their 2025 ``MAVn_*``
rate parameters, and Copter's default rate of 0 Hz for every group) and answers it with
no ack, as ``GCS_MAVLINK::handle_request_data_stream`` does.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Literal

from sitl_mock.mavlink.dialect import mavlink
from sitl_mock.mavlink.errors import SitlConfigError
from sitl_mock.mavlink.telemetry import STREAMABLE

__all__ = [
    "ARDUPILOT_STREAM_GROUPS",
    "MAX_STREAM_HZ",
    "Stream",
    "StreamPolicy",
    "get_message_interval",
    "rates_by_id",
    "request_data_stream",
    "set_message_interval",
    "streams_from_rates",
]

MAX_STREAM_HZ = 100.0
# ArduPilot clamps a requested interval to at most 60 s (GCS_MAVLINK::set_message_interval).
MAX_INTERVAL_S = 60.0

StreamPolicy = Literal["on-request", "always"]

_M = mavlink
#: MAV_DATA_STREAM id -> (the ``MAVn_`` rate parameter's suffix, the messages of that
#: group the mock emulates). Groups whose messages the mock does not emulate still
#: exist (their rate parameter is set), as ArduPilot's do.
ARDUPILOT_STREAM_GROUPS: dict[int, tuple[str, tuple[int, ...]]] = {
    _M.MAV_DATA_STREAM_RAW_SENSORS: ("RAW_SENS", ()),
    _M.MAV_DATA_STREAM_EXTENDED_STATUS: ("EXT_STAT", (_M.MAVLINK_MSG_ID_SYS_STATUS,)),
    _M.MAV_DATA_STREAM_RC_CHANNELS: ("RC_CHAN", ()),
    _M.MAV_DATA_STREAM_RAW_CONTROLLER: ("RAW_CTRL", ()),
    _M.MAV_DATA_STREAM_POSITION: (
        "POSITION",
        (_M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, _M.MAVLINK_MSG_ID_LOCAL_POSITION_NED),
    ),
    _M.MAV_DATA_STREAM_EXTRA1: ("EXTRA1", (_M.MAVLINK_MSG_ID_ATTITUDE,)),
    _M.MAV_DATA_STREAM_EXTRA2: ("EXTRA2", ()),
    _M.MAV_DATA_STREAM_EXTRA3: (
        "EXTRA3",
        (_M.MAVLINK_MSG_ID_SYSTEM_TIME, _M.MAVLINK_MSG_ID_EKF_STATUS_REPORT),
    ),
}


@dataclass
class Stream:
    """A periodic message: ``period_s`` None when off; ``next_due_s`` simulated."""

    msg_id: int
    default_period_s: float | None
    period_s: float | None
    next_due_s: float = 0.0
    sent: int = 0


def streams_from_rates(
    rates_hz: Mapping[int, float], policy: StreamPolicy = "always"
) -> dict[int, Stream]:
    """One stream per message id at its rate (0 Hz: known, but off by default).

    ``"on-request"``: every stream but HEARTBEAT starts off and has no default rate
    (MAV_CMD_SET_MESSAGE_INTERVAL with 0 stops it again), as on a stock ArduCopter.
    """
    out: dict[int, Stream] = {}
    for msg_id, hz in rates_hz.items():
        period = 1.0 / hz if hz > 0 else None
        if policy == "on-request" and msg_id != mavlink.MAVLINK_MSG_ID_HEARTBEAT:
            period = None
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
        stream.period_s = min(max(interval_us * 1e-6, 1.0 / MAX_STREAM_HZ), MAX_INTERVAL_S)
    stream.next_due_s = now_s
    return mavlink.MAV_RESULT_ACCEPTED


def request_data_stream(
    streams: dict[int, Stream], stream_id: int, rate_hz: int, start_stop: int, now_s: float
) -> list[tuple[str, float]]:
    """REQUEST_DATA_STREAM as ArduPilot handles it: ``start_stop`` 1 sets the group's
    rate (0 Hz stops it), 0 stops it, anything else is ignored; MAV_DATA_STREAM_ALL sets
    every group. Returns ``(rate parameter suffix, Hz)`` of each group it set (empty:
    ignored), for the ``MAVn_*`` parameters."""
    if start_stop == 0:
        hz = 0.0
    elif start_stop == 1:
        hz = float(min(max(rate_hz, 0), int(MAX_STREAM_HZ)))
    else:
        return []
    if stream_id == mavlink.MAV_DATA_STREAM_ALL:
        groups = list(ARDUPILOT_STREAM_GROUPS.values())
    elif stream_id in ARDUPILOT_STREAM_GROUPS:
        groups = [ARDUPILOT_STREAM_GROUPS[stream_id]]
    else:
        return []
    for _, msg_ids in groups:
        for msg_id in msg_ids:
            stream = streams.get(msg_id)
            if stream is None:
                stream = streams[msg_id] = Stream(msg_id, None, None)
            stream.period_s = 1.0 / hz if hz > 0 else None
            stream.next_due_s = now_s
    return [(suffix, hz) for suffix, _ in groups]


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
