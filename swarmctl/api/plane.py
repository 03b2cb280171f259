"""The control plane around one engagement host: REST (uvicorn), MQTT, hot swap, metrics.

:class:`ControlPlane` is an async context manager that runs in the controller's own
event loop: on enter it refuses a non-loopback bind without a token, connects the MQTT
publisher (in the background: a broker that is down does not delay anything), builds
the :class:`~swarmctl.hotswap.PolicyManager` and starts ``uvicorn.Server.serve()`` as a
task; on exit it stops the server and says "offline" on MQTT. ``swarmctl engage --api``
and ``swarmctl serve`` both use it; :func:`run_control_plane` is the one-call form.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import uvicorn

from policy.checkpoint import MAX_CHECKPOINT_BYTES
from swarmcore.world import TeamState
from swarmctl.api.auth import check_bind
from swarmctl.api.host import EngagementHost
from swarmctl.bridge import Bridge
from swarmctl.engagement import Event
from swarmctl.hotswap import PolicyManager, PolicyRecord, SwapEntry
from swarmctl.mqtt import EventKind, EventMsg, MqttPublisher, StatusMsg, VehicleStateMsg
from swarmctl.mqtt import parse_mqtt_url as parse_mqtt_url

__all__ = ["ControlPlane", "ControlPlaneConfig", "run_control_plane"]

log = logging.getLogger(__name__)

#: engagement event kinds -> MQTT event kinds
_EVENT_KINDS: dict[str, EventKind] = {
    "captured": "capture",
    "escaped": "escape",
    "engaged": "engagement_started",
    "ended": "engagement_ended",
    "released": "fault",
    "stale": "fault",
    "mode-failed": "fault",
    "hold-failed": "fault",
    "error": "fault",
}


@dataclass(frozen=True)
class ControlPlaneConfig:
    api_host: str = "127.0.0.1"
    api_port: int | None = 8080  # None: no REST API (MQTT only); 0: any free port
    token: str | None = None
    mqtt_url: str | None = None
    fleet: str = "default"
    state_rate_hz: float = 2.0
    mqtt_queue_size: int = 1000
    max_upload_bytes: int = MAX_CHECKPOINT_BYTES


class _QuietServer(uvicorn.Server):
    """uvicorn without its own signal handlers: the service decides what SIGTERM does."""

    @contextlib.contextmanager
    def capture_signals(self) -> Iterator[None]:
        yield


class ControlPlane:
    """See the module docstring. Not reentrant."""

    def __init__(
        self, host: EngagementHost, initial: PolicyRecord, config: ControlPlaneConfig
    ) -> None:
        check_bind(config.api_host, config.token)  # before anything listens
        if config.mqtt_url is not None:
            parse_mqtt_url(config.mqtt_url)
        self.host = host
        self.config = config
        self.token = config.token
        self.started_unix_s = time.time()
        self.publisher: MqttPublisher | None = None
        self.policies = PolicyManager(
            initial,
            lambda: host.scenario,
            target=host.controller,
            state=host.trial_state,
            ticks=host.ticks,
            on_change=self._on_policy_change,
            max_bytes=config.max_upload_bytes,
        )
        self.server: uvicorn.Server | None = None
        self._server_task: asyncio.Task[None] | None = None
        self._app: Any = None
        self._stack: contextlib.AsyncExitStack | None = None

    # ------------------------------------------------------------ lifecycle
    async def __aenter__(self) -> ControlPlane:
        if self._stack is not None:
            raise RuntimeError("a ControlPlane is not reentrant")
        stack = contextlib.AsyncExitStack()
        try:
            cfg = self.config
            if cfg.mqtt_url is not None:
                host, port = parse_mqtt_url(cfg.mqtt_url)
                pub = MqttPublisher(
                    host,
                    port,
                    fleet=cfg.fleet,
                    state_rate_hz=cfg.state_rate_hz,
                    queue_size=cfg.mqtt_queue_size,
                )
                self.publisher = await stack.enter_async_context(pub)
                self._publish_status()
                self.host.event_sinks.append(self._event_to_mqtt)
                self.host.tick_sinks.append(self._states_to_mqtt)
                stack.callback(self._unhook)
            if cfg.api_port is not None:
                await self._start_server()
                stack.push_async_callback(self._stop_server)
        except BaseException:
            await stack.aclose()
            raise
        self._stack = stack
        return self

    async def __aexit__(self, *exc: object) -> None:
        stack, self._stack = self._stack, None
        if stack is not None:
            await stack.aclose()
        self.publisher = None

    def _unhook(self) -> None:
        with contextlib.suppress(ValueError):
            self.host.event_sinks.remove(self._event_to_mqtt)
        with contextlib.suppress(ValueError):
            self.host.tick_sinks.remove(self._states_to_mqtt)

    async def _start_server(self) -> None:
        from swarmctl.api.app import create_app

        cfg = self.config
        app = create_app(self)
        self._app = app
        ucfg = uvicorn.Config(
            app,
            host=cfg.api_host,
            port=cfg.api_port or 0,
            log_level="warning",
            access_log=False,
            lifespan="on",
        )
        self.server = _QuietServer(ucfg)
        self._server_task = asyncio.create_task(self.server.serve(), name="control-plane-api")
        while not self.server.started:
            if self._server_task.done():
                # uvicorn logs the bind error and exits (SystemExit) instead of raising it
                exc = self._server_task.exception() if not self._server_task.cancelled() else None
                raise OSError(f"the API could not listen on {cfg.api_host}:{cfg.api_port}: {exc}")
            await asyncio.sleep(0.01)

    async def _stop_server(self) -> None:
        if self.server is None or self._server_task is None:
            return
        self.server.should_exit = True
        feed = getattr(self._app.state, "web", None)
        if feed is not None:
            feed.close()  # end the web view's streams: uvicorn waits for every response
        with contextlib.suppress(asyncio.CancelledError):
            await self._server_task
        self.server = self._server_task = None

    @property
    def port(self) -> int | None:
        """The bound API port (useful with ``api_port=0``)."""
        if self.server is None or not self.server.servers:
            return None
        return int(self.server.servers[0].sockets[0].getsockname()[1])

    @property
    def url(self) -> str | None:
        port = self.port
        return None if port is None else f"http://{self.config.api_host}:{port}"

    # ------------------------------------------------------------ MQTT wiring
    def _publish_status(self) -> None:
        if self.publisher is None:
            return
        self.publisher.set_status(
            StatusMsg(
                state="online",
                engagement=self.host.scenario_label if self.host.flying else None,
                policy_id=self.policies.current.id,
            )
        )

    def _on_policy_change(self, entry: SwapEntry, record: PolicyRecord) -> None:
        log.info("policy %s: %s -> %s", entry.action, entry.from_id[:12], entry.to_id[:12])
        if self.publisher is not None:
            self.publisher.publish_event(
                EventMsg(
                    kind=entry.action,
                    message=f"{entry.action} to {record.name}",
                    policy_id=record.id,
                    data=entry.as_dict(),
                )
            )
            self._publish_status()

    def _event_to_mqtt(self, ev: Event) -> None:
        if self.publisher is None:
            return
        kind = _EVENT_KINDS.get(ev.kind)
        if kind is None:
            return  # discovery, params, holds: the REST status shows them
        self.publisher.publish_event(
            EventMsg(
                kind=kind,
                message=ev.text,
                sysid=ev.sysid,
                policy_id=self.policies.current.id,
                data={"engagement_kind": ev.kind, "t_s": round(ev.t_s, 3)},
            )
        )
        if kind in ("engagement_started", "engagement_ended"):
            self._publish_status()

    def _states_to_mqtt(self, bridge: Bridge, state: TeamState, now_s: float) -> None:
        pub = self.publisher
        if pub is None:
            return
        t_unix = time.time()
        reg = bridge.registry.vehicles
        for role, ids, pos, vel in (
            ("pursuer", bridge.pursuer_ids, state.p_pos[0], state.p_vel[0]),
            ("evader", bridge.target_ids, state.e_pos[0], state.e_vel[0]),
        ):
            for i, sysid in enumerate(ids):
                if not pub.state_due(sysid):
                    continue  # cheap check first: the model is only built when it will go
                v = reg.get(sysid)
                pub.publish_state(
                    VehicleStateMsg(
                        sysid=sysid,
                        role=role,
                        t_unix_s=t_unix,
                        pos_enu_m=tuple(pos[i].tolist()),
                        vel_enu_m_s=tuple(vel[i].tolist()),
                        rpy_rad=tuple(state.p_rpy[0, i].tolist()) if role == "pursuer" else None,
                        mode=v.mode_name if v is not None else None,
                        armed=v.armed if v is not None else None,
                        active=bool(state.p_active[0, i]) if role == "pursuer" else bool(
                            state.e_active[0, i]
                        ),
                    )
                )


@contextlib.asynccontextmanager
async def run_control_plane(
    host: EngagementHost, initial: PolicyRecord, **config: Any
) -> Any:
    """``async with run_control_plane(host, record, api_port=8080, token=T) as plane``."""
    async with ControlPlane(host, initial, ControlPlaneConfig(**config)) as plane:
        yield plane
