"""The MQTT publisher against a real mosquitto on loopback: topics, bodies, retained
status, last will, bounded queues, and a broker outage in the middle of a stream."""

from __future__ import annotations

import asyncio
import contextlib
import inspect
import json
import os
import signal
import subprocess
import sys
from collections.abc import AsyncIterator, Callable, Iterator
from pathlib import Path

import aiomqtt
import pytest
from mosquitto import Mosquitto, running_broker

from swarmctl.mqtt import (
    EventMsg,
    MqttPublisher,
    MqttUrlError,
    StatusMsg,
    VehicleStateMsg,
    message_schemas,
    parse_mqtt_url,
)

FLEET = "test"
pytestmark = pytest.mark.timeout(60)


@pytest.fixture
def broker() -> Iterator[Mosquitto]:
    with running_broker() as b:
        yield b


class Recorder:
    """A real subscriber on ``swarmctl/<fleet>/#`` that records (topic, json, retain)."""

    def __init__(self) -> None:
        self.messages: list[tuple[str, dict, bool]] = []
        self._new = asyncio.Event()

    async def wait_for(
        self, pred: Callable[[str, dict], bool], timeout_s: float = 10.0
    ) -> tuple[str, dict]:
        async with asyncio.timeout(timeout_s):
            while True:
                for topic, body, _ in self.messages:
                    if pred(topic, body):
                        return topic, body
                self._new.clear()
                await self._new.wait()

    def bodies(self, topic_suffix: str) -> list[dict]:
        return [b for t, b, _ in self.messages if t.endswith(topic_suffix)]


@contextlib.asynccontextmanager
async def recording(broker: Mosquitto, fleet: str = FLEET) -> AsyncIterator[Recorder]:
    rec = Recorder()
    async with aiomqtt.Client(broker.host, broker.port, identifier=None) as client:
        await client.subscribe(f"swarmctl/{fleet}/#", qos=1)

        async def pump() -> None:
            async for msg in client.messages:
                payload = msg.payload if isinstance(msg.payload, bytes) else b""
                rec.messages.append((str(msg.topic), json.loads(payload), bool(msg.retain)))
                rec._new.set()

        task = asyncio.create_task(pump())
        try:
            yield rec
        finally:
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError, aiomqtt.MqttError):
                await task


def _state(sysid: int, x: float = 0.0) -> VehicleStateMsg:
    return VehicleStateMsg(
        sysid=sysid,
        role="pursuer",
        t_unix_s=1.0,
        pos_enu_m=(x, 2.0, 30.0),
        vel_enu_m_s=(1.0, 0.0, 0.0),
        rpy_rad=(0.0, 0.1, 0.2),
        mode="OFFBOARD",
        armed=True,
    )


def _publisher(broker: Mosquitto, **kw: object) -> MqttPublisher:
    kw.setdefault("backoff_max_s", 0.5)
    return MqttPublisher(broker.host, broker.port, fleet=FLEET, **kw)  # type: ignore[arg-type]


async def test_topics_and_bodies(broker: Mosquitto) -> None:
    async with recording(broker) as rec, _publisher(broker) as pub:
        pub.publish_state(_state(3, x=5.0))
        pub.publish_event(EventMsg(kind="swap", policy_id="ab" * 32, message="swapped"))
        topic, body = await rec.wait_for(lambda t, b: t.endswith("/vehicles/3/state"))
        assert topic == "swarmctl/test/vehicles/3/state"
        assert VehicleStateMsg.model_validate(body).pos_enu_m == (5.0, 2.0, 30.0)
        _, ev = await rec.wait_for(lambda t, b: t == "swarmctl/test/events")
        assert EventMsg.model_validate(ev).kind == "swap"
        _, st = await rec.wait_for(lambda t, b: t == "swarmctl/test/status")
        assert st["state"] == "online"
        assert pub.stats.connected and pub.stats.sent["event"] == 1


async def test_status_is_retained_and_offline_on_clean_exit(broker: Mosquitto) -> None:
    async with recording(broker) as rec, _publisher(broker) as pub:
        pub.set_status(StatusMsg(state="online", engagement="5v2@v1"))
        await rec.wait_for(lambda t, b: t.endswith("/status") and b["engagement"] == "5v2@v1")
        # A subscriber that arrives later still learns the status (retained).
        async with recording(broker) as late:
            _, st = await late.wait_for(lambda t, b: t.endswith("/status"))
            assert st == {**st, "state": "online", "engagement": "5v2@v1"}
            assert late.messages[0][2] is True  # delivered as a retained message
    async with recording(broker) as after:
        _, st = await after.wait_for(lambda t, b: t.endswith("/status"))
        assert st["state"] == "offline"


async def test_last_will_says_offline_when_the_service_dies(
    broker: Mosquitto, tmp_path: Path
) -> None:
    script = tmp_path / "pub.py"
    script.write_text(
        "import asyncio, sys\n"
        "from swarmctl.mqtt import MqttPublisher\n"
        "async def main():\n"
        f"    async with MqttPublisher('127.0.0.1', {broker.port}, fleet='{FLEET}'"
        ", keepalive_s=2) as pub:\n"
        "        while pub.stats.sent['status'] < 1:\n"
        "            await asyncio.sleep(0.02)\n"
        "        print('up', flush=True)\n"
        "        await asyncio.sleep(60)\n"
        "asyncio.run(main())\n"
    )
    async with recording(broker) as rec:
        proc = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE)
        try:
            line = await asyncio.to_thread(proc.stdout.readline)  # type: ignore[union-attr]
            assert line.strip() == b"up"
            await rec.wait_for(lambda t, b: t.endswith("/status") and b["state"] == "online")
            os.kill(proc.pid, signal.SIGKILL)  # no goodbye: only the will can tell
            await rec.wait_for(lambda t, b: t.endswith("/status") and b["state"] == "offline")
        finally:
            proc.kill()
            proc.wait()
            if proc.stdout:
                proc.stdout.close()


def test_state_rate_limit_is_per_vehicle() -> None:
    pub = MqttPublisher("127.0.0.1", 1, fleet=FLEET, state_rate_hz=2.0)
    accepted = [pub.publish_state(_state(1), now_s=t) for t in (0.0, 0.1, 0.3, 0.49, 0.5, 0.7)]
    assert accepted == [True, False, False, False, True, False]
    assert pub.publish_state(_state(2), now_s=0.1)  # another vehicle has its own budget
    assert pub.stats.rate_skipped == 4 and pub.queued == 3


async def test_full_queue_drops_the_oldest(broker: Mosquitto) -> None:
    pub = _publisher(broker, queue_size=3)
    for i in range(5):
        pub.publish_event(EventMsg(kind="fault", data={"i": i}))
    assert pub.stats.dropped["event"] == 2 and pub.queued == 3
    async with recording(broker) as rec, pub:
        await rec.wait_for(lambda t, b: t.endswith("/events") and b["data"]["i"] == 4)
        await asyncio.sleep(0.1)
        assert [b["data"]["i"] for b in rec.bodies("/events")] == [2, 3, 4]


def test_publish_never_awaits() -> None:
    # The controller calls these from its tick: they must be plain functions.
    for name in ("publish_state", "publish_event", "set_status"):
        assert not inspect.iscoroutinefunction(getattr(MqttPublisher, name))


async def test_broker_stopped_and_restarted_mid_stream(broker: Mosquitto) -> None:
    pub = _publisher(broker, queue_size=50, backoff_min_s=0.05, publish_timeout_s=1.0)
    async with pub:
        async with recording(broker) as rec:
            for i in range(20):
                pub.publish_event(EventMsg(kind="capture", data={"i": i}))
            await rec.wait_for(lambda t, b: t.endswith("/events") and b["data"]["i"] == 19)
        broker.stop()
        async with asyncio.timeout(10):
            while pub.stats.connected:
                await asyncio.sleep(0.02)
        # Outage: the caller keeps publishing, synchronously; the queue keeps the newest.
        for i in range(100, 180):
            pub.publish_event(EventMsg(kind="capture", data={"i": i}))
            pub.publish_state(_state(1, x=float(i)), now_s=float(i))
        assert pub.stats.dropped["event"] >= 30 and pub.stats.dropped["state"] >= 30
        assert pub.queued <= 100
        broker.start()
        async with recording(broker) as rec:
            pub.publish_event(EventMsg(kind="escape", data={"i": 999}))
            await rec.wait_for(lambda t, b: t.endswith("/events") and b["data"]["i"] == 999)
            await rec.wait_for(lambda t, b: t.endswith("/status") and b["state"] == "online")
            got = [b["data"]["i"] for b in rec.bodies("/events")]
            # What survived the outage is the newest of it, in order.
            assert 179 in got and 100 not in got
            assert got == sorted(got)
        assert pub.stats.connects >= 2 and pub.stats.connect_failures >= 1


def test_url_parsing() -> None:
    assert parse_mqtt_url("mqtt://127.0.0.1:1884") == ("127.0.0.1", 1884)
    assert parse_mqtt_url("mqtt://broker") == ("broker", 1883)
    for bad in ("http://x:1", "mqtt://", "mqtt://h:99999", "mqtt://h/topic"):
        with pytest.raises(MqttUrlError):
            parse_mqtt_url(bad)


def test_schemas_are_documented() -> None:
    schemas = message_schemas()
    assert set(schemas) == {
        "swarmctl/<fleet>/vehicles/<sysid>/state",
        "swarmctl/<fleet>/events",
        "swarmctl/<fleet>/status",
    }
    assert "pos_enu_m" in schemas["swarmctl/<fleet>/vehicles/<sysid>/state"]["properties"]
    # The published copy for integrators (deploy/mqtt-schemas.json) is the code's.
    doc = Path(__file__).resolve().parents[1] / "deploy" / "mqtt-schemas.json"
    assert json.loads(doc.read_text()) == json.loads(json.dumps(schemas)), (
        "regenerate deploy/mqtt-schemas.json: python -c 'import json; from swarmctl.mqtt "
        "import message_schemas as m; print(json.dumps(m(), indent=2, sort_keys=True))'"
    )
