"""MQTT telemetry for dashboards: vehicle states, engagement events, service status.

Topics (``<fleet>`` from the config, default ``default``):

- ``swarmctl/<fleet>/vehicles/<sysid>/state``: :class:`VehicleStateMsg`, QoS 0, at most
  ``state_rate_hz`` per vehicle (extra states are skipped, not queued);
- ``swarmctl/<fleet>/events``: :class:`EventMsg` (capture, escape, swap, rollback, fault,
  engagement start/end), QoS 1;
- ``swarmctl/<fleet>/status``: :class:`StatusMsg`, QoS 1, retained; the broker publishes
  the last will ``{"state": "offline"}`` if the service vanishes without a goodbye.

Every body is the JSON of a pydantic model; ``message_schemas()`` gives their JSON
schemas, published for integrators as ``deploy/mqtt-schemas.json`` (a test keeps it
equal to the code). The publisher never blocks its caller: ``publish_*``
append to bounded in-memory queues that drop the *oldest* entry when full (and count
it), and one background task drains them to the broker, reconnecting with jittered
exponential backoff. A broker that is down or slow therefore costs the control tick one
deque append, nothing more.
"""

from __future__ import annotations

import asyncio
import collections
import logging
import random
import time
import uuid
from dataclasses import dataclass, field
from typing import Any, Literal, Self
from urllib.parse import urlsplit

import aiomqtt
from pydantic import BaseModel, ConfigDict, Field

__all__ = [
    "EventKind",
    "EventMsg",
    "MqttPublisher",
    "MqttStats",
    "MqttUrlError",
    "StatusMsg",
    "VehicleStateMsg",
    "message_schemas",
    "parse_mqtt_url",
]

log = logging.getLogger(__name__)

EventKind = Literal[
    "capture", "escape", "swap", "rollback", "fault", "engagement_started", "engagement_ended"
]


class _Msg(BaseModel):
    model_config = ConfigDict(extra="forbid")


class VehicleStateMsg(_Msg):
    """One pursuer's or evader's state, in the world ENU frame of the engagement."""

    sysid: int = Field(ge=1, le=255, description="MAVLink system id")
    role: Literal["pursuer", "evader"]
    t_unix_s: float = Field(description="wall-clock time of the telemetry snapshot")
    pos_enu_m: tuple[float, float, float] = Field(description="position, ENU metres")
    vel_enu_m_s: tuple[float, float, float] = Field(description="velocity, ENU m/s")
    rpy_rad: tuple[float, float, float] | None = Field(
        default=None, description="roll, pitch, yaw (ENU/FLU), rad; absent for tracked targets"
    )
    mode: str | None = Field(default=None, description="flight mode name, e.g. OFFBOARD")
    armed: bool | None = None
    active: bool = Field(default=True, description="flying with the team (not stale/released)")


class EventMsg(_Msg):
    """Something an integrator wants to hear about once, reliably (QoS 1)."""

    kind: EventKind
    t_unix_s: float = Field(default_factory=time.time)
    message: str = Field(default="", description="human-readable summary")
    sysid: int | None = Field(default=None, description="the vehicle concerned, if any")
    policy_id: str | None = Field(default=None, description="sha256 of the policy concerned")
    data: dict[str, Any] = Field(default_factory=dict, description="kind-specific details")


class StatusMsg(_Msg):
    """The service's liveness and what it is doing (retained)."""

    state: Literal["online", "offline"]
    t_unix_s: float = Field(default_factory=time.time)
    engagement: str | None = Field(default=None, description="running scenario label, if any")
    policy_id: str | None = None


def message_schemas() -> dict[str, dict[str, Any]]:
    """JSON schema of every message body, keyed by topic pattern."""
    return {
        "swarmctl/<fleet>/vehicles/<sysid>/state": VehicleStateMsg.model_json_schema(),
        "swarmctl/<fleet>/events": EventMsg.model_json_schema(),
        "swarmctl/<fleet>/status": StatusMsg.model_json_schema(),
    }


class MqttUrlError(ValueError):
    """An ``--mqtt`` URL that is not ``mqtt://HOST[:PORT]``."""

    def __init__(self, url: str, reason: str) -> None:
        self.url = url
        self.reason = reason
        super().__init__(f"invalid MQTT URL {url!r}: {reason} (expected mqtt://HOST[:PORT])")


def parse_mqtt_url(url: str) -> tuple[str, int]:
    """``mqtt://HOST[:PORT]`` -> ``(host, port)``; the port defaults to 1883."""
    parts = urlsplit(url)
    if parts.scheme != "mqtt":
        raise MqttUrlError(url, f"scheme must be mqtt, got {parts.scheme or 'none'!r}")
    if not parts.hostname:
        raise MqttUrlError(url, "no host")
    if parts.path not in ("", "/") or parts.query or parts.fragment:
        raise MqttUrlError(url, "a path, query or fragment is not allowed")
    try:
        port = parts.port or 1883
    except ValueError as exc:
        raise MqttUrlError(url, "the port is not a number in 1..65535") from exc
    return parts.hostname, port


@dataclass
class MqttStats:
    """Counters a dashboard (and ``/metrics``) reads; plain ints, updated in the loop."""

    connected: bool = False
    connects: int = 0
    connect_failures: int = 0
    sent: dict[str, int] = field(default_factory=lambda: {"state": 0, "event": 0, "status": 0})
    dropped: dict[str, int] = field(default_factory=lambda: {"state": 0, "event": 0})
    rate_skipped: int = 0

    @property
    def dropped_total(self) -> int:
        return sum(self.dropped.values())


@dataclass(frozen=True)
class _Out:
    topic: str
    payload: bytes
    qos: int
    retain: bool = False


class MqttPublisher:
    """Publishes to one broker from a background task; see the module docstring.

    Use as ``async with MqttPublisher(host, port, fleet=...) as pub: pub.publish_event(...)``.
    Entering does not wait for the broker: a broker that is down at start is retried with
    backoff like one that goes down later. Reusable, not reentrant.
    """

    def __init__(
        self,
        host: str,
        port: int = 1883,
        *,
        fleet: str = "default",
        state_rate_hz: float = 2.0,
        queue_size: int = 1000,
        backoff_min_s: float = 0.2,
        backoff_max_s: float = 10.0,
        publish_timeout_s: float = 3.0,
        keepalive_s: int = 15,
        close_flush_s: float = 2.0,
        client_id: str | None = None,
    ) -> None:
        if "/" in fleet or "+" in fleet or "#" in fleet or not fleet:
            raise ValueError(f"fleet {fleet!r} must be non-empty, without '/', '+' or '#'")
        if not state_rate_hz > 0:
            raise ValueError(f"state_rate_hz must be positive, got {state_rate_hz}")
        if queue_size < 1:
            raise ValueError(f"queue_size must be at least 1, got {queue_size}")
        self.host, self.port, self.fleet = host, port, fleet
        self.state_period_s = 1.0 / state_rate_hz
        self.backoff_min_s, self.backoff_max_s = backoff_min_s, backoff_max_s
        self.publish_timeout_s = publish_timeout_s
        self.keepalive_s = keepalive_s
        self.close_flush_s = close_flush_s
        self.client_id = client_id or f"swarmctl-{fleet}-{uuid.uuid4().hex[:8]}"
        self.stats = MqttStats()
        self._states: collections.deque[_Out] = collections.deque(maxlen=queue_size)
        self._events: collections.deque[_Out] = collections.deque(maxlen=queue_size)
        self._status: _Out | None = None
        self._status_sent = True
        self._last_state_at: dict[int, float] = {}
        self._wake = asyncio.Event()
        self._closing = False
        self._task_group: asyncio.TaskGroup | None = None
        self._runner: asyncio.Task[None] | None = None

    # -- topics -----------------------------------------------------------------------
    @property
    def prefix(self) -> str:
        return f"swarmctl/{self.fleet}"

    def state_topic(self, sysid: int) -> str:
        return f"{self.prefix}/vehicles/{sysid}/state"

    @property
    def events_topic(self) -> str:
        return f"{self.prefix}/events"

    @property
    def status_topic(self) -> str:
        return f"{self.prefix}/status"

    # -- the non-blocking producer side -------------------------------------------------
    def state_due(self, sysid: int, now_s: float | None = None) -> bool:
        """Whether a state of ``sysid`` would go out now (build the message only then)."""
        now_s = time.monotonic() if now_s is None else now_s
        last = self._last_state_at.get(sysid)
        return last is None or now_s - last >= self.state_period_s

    def publish_state(self, msg: VehicleStateMsg, *, now_s: float | None = None) -> bool:
        """Queue a vehicle state unless one went out less than a state period ago."""
        now_s = time.monotonic() if now_s is None else now_s
        last = self._last_state_at.get(msg.sysid)
        if last is not None and now_s - last < self.state_period_s:
            self.stats.rate_skipped += 1
            return False
        self._last_state_at[msg.sysid] = now_s
        self._enqueue(self._states, "state", _Out(self.state_topic(msg.sysid), _body(msg), 0))
        return True

    def publish_event(self, msg: EventMsg) -> None:
        self._enqueue(self._events, "event", _Out(self.events_topic, _body(msg), 1))

    def set_status(self, msg: StatusMsg) -> None:
        """Replace the retained status; it is (re)published on every (re)connect."""
        self._status = _Out(self.status_topic, _body(msg), 1, retain=True)
        self._status_sent = False
        self._wake.set()

    def _enqueue(self, queue: collections.deque[_Out], kind: str, out: _Out) -> None:
        if len(queue) == queue.maxlen:
            self.stats.dropped[kind] += 1  # the deque drops the oldest on append
            n = self.stats.dropped[kind]
            if n == 1 or n % 1000 == 0:  # a line per thousand: an outage must not flood the log
                log.warning("mqtt: %s queue full (broker down or slow): %d dropped", kind, n)
        queue.append(out)
        self._wake.set()

    @property
    def queued(self) -> int:
        return len(self._states) + len(self._events)

    # -- lifecycle ------------------------------------------------------------------------
    async def __aenter__(self) -> Self:
        if self._task_group is not None:
            raise RuntimeError("MqttPublisher is reusable but not reentrant")
        self._closing = False
        if self._status is None:
            self.set_status(StatusMsg(state="online"))
        self._task_group = asyncio.TaskGroup()
        await self._task_group.__aenter__()
        self._runner = self._task_group.create_task(self._run(), name=f"mqtt:{self.client_id}")
        return self

    async def __aexit__(self, *exc_info: object) -> None:
        if self._task_group is None or self._runner is None:
            raise RuntimeError("MqttPublisher exited without being entered")
        # A graceful goodbye: say "offline" ourselves (a clean disconnect fires no will),
        # then give the runner a short while to flush.
        self._closing = True
        self.set_status(StatusMsg(state="offline"))
        try:
            async with asyncio.timeout(self.close_flush_s):
                await asyncio.shield(self._runner)
        except TimeoutError:
            self._runner.cancel()
        finally:
            await self._task_group.__aexit__(None, None, None)
            self._task_group = self._runner = None
            self.stats.connected = False
            self._status = None

    async def _run(self) -> None:
        attempt = 0
        will = aiomqtt.Will(self.status_topic, _body(StatusMsg(state="offline")), 1, True)
        while True:
            try:
                async with aiomqtt.Client(
                    self.host,
                    self.port,
                    identifier=self.client_id,
                    will=will,
                    keepalive=self.keepalive_s,
                    timeout=self.publish_timeout_s,
                ) as client:
                    attempt = 0
                    self.stats.connected = True
                    self.stats.connects += 1
                    log.info("mqtt: connected to %s:%d", self.host, self.port)
                    self._status_sent = False  # retained status again after a broker restart
                    if await self._drain(client):
                        return
            except Exception as exc:
                # MqttError is the usual case; anything else is a bug worth a log line, but
                # it must never cancel the task group (and with it the controller).
                self.stats.connected = False
                self.stats.connect_failures += 1
                if self._closing:
                    return
                delay = min(self.backoff_max_s, self.backoff_min_s * 2**attempt)
                delay *= random.uniform(0.5, 1.0)  # jitter: many clients never retry in step
                attempt = min(attempt + 1, 16)
                log.warning(
                    "mqtt: %s; retrying in %.2f s",
                    exc,
                    delay,
                    exc_info=not isinstance(exc, aiomqtt.MqttError),
                )
                await asyncio.sleep(delay)

    async def _drain(self, client: aiomqtt.Client) -> bool:
        """Send until closing (True) or until the connection fails (raises MqttError)."""
        # We never subscribe, so the message iterator only ever ends by raising MqttError
        # on a disconnect: the public way to notice a dead broker while idle.
        watch = asyncio.ensure_future(anext(client.messages))
        try:
            while True:
                await self._send_pending(client)
                if self._closing:
                    return True
                self._wake.clear()
                if self._status_sent and not self._events and not self._states:
                    waiter = asyncio.ensure_future(self._wake.wait())
                    done, _ = await asyncio.wait(
                        {waiter, watch}, return_when=asyncio.FIRST_COMPLETED
                    )
                    if watch in done:
                        waiter.cancel()
                        watch.result()  # raises MqttError: disconnected
                        watch = asyncio.ensure_future(anext(client.messages))
        finally:
            watch.cancel()
            if watch.done() and not watch.cancelled():
                watch.exception()  # retrieved: no "exception never retrieved" noise

    async def _send_pending(self, client: aiomqtt.Client) -> None:
        if self._status is not None and not self._status_sent:
            out = self._status
            await self._send(client, out)
            if out is self._status:
                self._status_sent = True
            self.stats.sent["status"] += 1
        # Events first: they are rare and each matters; states are superseded anyway.
        for queue, kind in ((self._events, "event"), (self._states, "state")):
            while queue:
                # Peek, send, then pop: a message that failed goes out after reconnect.
                out = queue[0]
                await self._send(client, out)
                if queue and queue[0] is out:
                    queue.popleft()
                self.stats.sent[kind] += 1

    async def _send(self, client: aiomqtt.Client, out: _Out) -> None:
        await client.publish(
            out.topic, out.payload, qos=out.qos, retain=out.retain, timeout=self.publish_timeout_s
        )


def _body(msg: BaseModel) -> bytes:
    return msg.model_dump_json().encode()
