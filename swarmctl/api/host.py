"""What the control plane drives: the engagement that is flying (or the next one).

:class:`EngagementHost` is the one contract between the REST API / MQTT and the bridge.
It follows one :class:`~swarmctl.bridge.Bridge` at a time, attached by the engagement's
``on_start`` hook, and hears its events through ``on_event``:

- ``swarmctl engage --api``: the engage command flies one engagement and hands the host
  its hooks and its task (:meth:`track`); ``POST /engagements`` is refused (409), ``stop``
  cancels the flight, which holds every pursuer before it returns;
- ``swarmctl serve``: the host owns a ``launcher`` (the embedded mock, or the configured
  links) and starts one engagement per ``POST /engagements``.

Everything here runs on the event loop, like the controller: reads of the controller's
state are consistent because nothing else runs during them.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from collections import deque
from collections.abc import Callable, Coroutine
from typing import TYPE_CHECKING, Any, Literal, Protocol

import numpy as np
import torch

from policy.base import Policy
from swarmcore.scenario import Scenario
from swarmcore.world import TeamState
from swarmctl.api.models import EngagementInfo, EventInfo, StartEngagement, VehicleInfo
from swarmctl.bridge import Bridge
from swarmctl.controller import Controller
from swarmctl.engagement import EngagementResult, Event
from swarmctl.errors import SwarmctlError
from swarmctl.hotswap import HotSwapError, PolicyManager
from swarmctl.spec import Engagement

if TYPE_CHECKING:
    from swarmctl.mqtt import MqttPublisher

__all__ = [
    "EngagementHost",
    "HostError",
    "Launcher",
    "NoEngagement",
    "PlaneState",
    "StartRefused",
    "TickSink",
]

log = logging.getLogger(__name__)

State = Literal["idle", "starting", "running", "stopping", "finished"]

class Launcher(Protocol):
    """What ``swarmctl serve`` flies engagements with (``launchers.SpecLauncher``).

    ``plan(request, default)`` checks the request against serve's spec at once (raising
    a :class:`HostError`) and resolves it (``default``: the scenario already loaded for
    requests that name none); ``fly(plan, policy, on_event, on_start)`` is the flight."""

    def plan(self, request: StartEngagement | None, default: Scenario | None = None) -> Engagement:
        ...

    def fly(
        self,
        plan: Engagement,
        policy: Policy,
        on_event: Callable[[Event], None],
        on_start: Callable[..., None],
    ) -> Coroutine[Any, Any, EngagementResult]: ...


class PlaneState(Protocol):
    """What the app, its routes and the metrics read of the control plane
    (:class:`~swarmctl.api.plane.ControlPlane` is one): the plane builds the app, so the
    app knows it only by this, and no module of the API imports the plane back."""

    host: EngagementHost
    policies: PolicyManager
    publisher: MqttPublisher | None
    started_unix_s: float


class TickSink(Protocol):
    def __call__(self, bridge: Bridge, state: TeamState, now_s: float) -> None: ...


class HostError(SwarmctlError):
    """A request the host cannot carry out now; ``status_code`` maps it to HTTP."""

    status_code = 409
    code = "conflict"

    def __init__(self, reason: str) -> None:
        self.reason = reason
        super().__init__(reason)


class NoEngagement(HostError):
    code = "no_engagement"


class StartRefused(HostError):
    code = "start_refused"


class BadPolicy(HostError):
    """A start request names a policy that cannot fly its scenario (400)."""

    status_code = 400
    code = "bad_policy"


class EngagementHost:
    """The engagement the control plane shows and steers; see the module docstring."""

    def __init__(
        self,
        scenario: Scenario,
        *,
        launcher: Launcher | None = None,
        recent_events: int = 50,
    ) -> None:
        self.default_scenario = scenario
        self.launcher = launcher
        self.bridge: Bridge | None = None
        self.last_controller: Controller | None = None  # stays after an engagement, for stats
        self.state: State = "idle"
        self.scenario_label: str | None = None
        self.started_at_unix_s: float | None = None
        self.result: EngagementResult | None = None
        self.stop_reason: str | None = None
        self.events: deque[Event] = deque(maxlen=recent_events)
        self.event_sinks: list[Callable[[Event], None]] = []
        self.tick_sinks: list[TickSink] = []
        self._task: asyncio.Task[Any] | None = None
        self._running_scenario: Scenario | None = None
        self._starting_policy: str | None = None  # what start() set flying, until it ticks

    # ------------------------------------------------------------ engagement hooks
    def on_start(self, bridge: Bridge, _sitl: object = None) -> None:
        """The engagement's ``on_start``: its bridge is up, its controller ticking."""
        self.bridge = bridge
        self.last_controller = bridge.controller
        self._running_scenario = bridge.scenario
        self.scenario_label = bridge.scenario.label
        self.state = "starting"
        bridge.controller.listeners.append(self._on_tick)

    def on_event(self, ev: Event) -> None:
        self.events.append(ev)
        if ev.kind == "engaged" and self.state == "starting":
            self.state = "running"
        for sink in self.event_sinks:
            try:
                sink(ev)
            except Exception:  # a dashboard's problem must never end an engagement
                log.exception("event sink failed")

    def _on_tick(self, state: TeamState, _act: torch.Tensor, now_s: float) -> None:
        bridge = self.bridge
        if bridge is None:
            return
        for sink in self.tick_sinks:
            try:
                sink(bridge, state, now_s)
            except Exception:
                log.exception("tick sink failed")

    def track(self, task: asyncio.Task[Any]) -> None:
        """The flight task of ``swarmctl engage`` (what ``stop`` cancels)."""
        self._task = task
        self.started_at_unix_s = time.time()
        self.state = "starting"
        task.add_done_callback(self._done)

    def finished(self, result: EngagementResult | None, reason: str | None = None) -> None:
        self.result = result
        self.state = "finished"
        if self.bridge is not None:
            with contextlib.suppress(ValueError):
                self.bridge.controller.listeners.remove(self._on_tick)
        self.bridge = None
        self._running_scenario = None
        outcome = result.outcome if result else "aborted"
        why = self.stop_reason or reason or (result.reason if result else "")
        self.on_event(Event(0.0, "ended", None, f"{outcome}: {why}"))

    def _done(self, task: asyncio.Task[Any]) -> None:
        if self.state == "finished":
            return
        if task.cancelled():
            self.finished(None, "cancelled")
            return
        exc = task.exception()
        if exc is not None:
            log.error("engagement failed: %s", exc, exc_info=exc)
            self.finished(None, f"{type(exc).__name__}: {exc}")
            return
        res = task.result()
        self.finished(res if isinstance(res, EngagementResult) else None)

    # ------------------------------------------------------------ what the API reads
    @property
    def flying(self) -> bool:
        return self._task is not None and not self._task.done()

    @property
    def scenario(self) -> Scenario:
        """The scenario uploads are validated against: the running one, else the default."""
        return self._running_scenario or self.default_scenario

    def controller(self) -> Controller | None:
        """The controller flying now (swap target), or None between engagements."""
        return self.bridge.controller if self.bridge is not None else None

    def ticks(self) -> int | None:
        ctl = self.controller()
        return None if ctl is None else ctl.stats.ticks

    def trial_state(self) -> TeamState | None:
        """The current observations (copied: telemetry arrays change under the thread)."""
        b = self.bridge
        if b is None or not b.controller.engaged:
            return None
        ctl, tel = b.controller, b.telemetry
        fresh = tel.fresh(0, b.clock.now())
        st = tel.team_state(ctl.team_mask & fresh, ctl.e_active, ctl.t_engagement_s)
        if not bool(st.p_active.any()):
            return None
        return st.map(torch.Tensor.clone)

    def info(self) -> EngagementInfo:
        ctl = self.controller()
        res = self.result
        policy = (
            ctl.policy.name if ctl is not None else (res.policy if res else self._starting_policy)
        )
        return EngagementInfo(
            state=self.state,
            scenario=self.scenario_label,
            policy=policy,
            started_at_unix_s=self.started_at_unix_s,
            t_engagement_s=round(ctl.t_engagement_s, 3) if ctl is not None and ctl.engaged else (
                res.duration_s if res else None
            ),
            outcome=res.outcome if res and self.state == "finished" else None,
            reason=(self.stop_reason or (res.reason if res else None))
            if self.state == "finished"
            else None,
            events=[EventInfo(**e.as_dict()) for e in list(self.events)[-20:]],
        )

    def vehicles(self) -> list[VehicleInfo]:
        b = self.bridge
        if b is None:
            return []
        out: list[VehicleInfo] = []
        now = b.clock.now()
        tel, reg, ctl = b.telemetry, b.registry, b.controller
        for role_i, (role, ids) in enumerate(
            (("pursuer", b.pursuer_ids), ("evader", b.target_ids))
        ):
            for i, sysid in enumerate(ids):
                v = reg.vehicles.get(sysid)
                has_pos = tel.has_position(sysid)
                out.append(
                    VehicleInfo(
                        sysid=sysid,
                        role=role,
                        seen=v is not None,
                        autopilot=v.autopilot.name if v is not None and v.autopilot else None,
                        mode=v.mode_name if v is not None else None,
                        armed=v.armed if v is not None else None,
                        in_team=bool(ctl.team_mask[i]) if role == "pursuer" else None,
                        released=v.released if v is not None else None,
                        pos_enu_m=_row(tel.pos_enu_m[role_i][i]) if has_pos else None,
                        vel_enu_m_s=_row(tel.vel_enu_m_s[role_i][i]) if has_pos else None,
                        position_age_s=round(tel.position_age_s(sysid, now), 3)
                        if has_pos
                        else None,
                    )
                )
        return out

    # ------------------------------------------------------------ what the API asks
    async def start(self, req: StartEngagement, policies: PolicyManager) -> EngagementInfo:
        """Start the engagement ``req`` asks for (its keys over serve's spec).

        Every check runs before any state changes: a refusal (400 naming the key, 409)
        leaves the last engagement's result in place. A request naming a ``policy``
        swaps to it (in the swap history, so a rollback restores the one before)."""
        from policy.registry import PolicySpecError

        if self.launcher is None:
            raise StartRefused(
                "this process flies one engagement (swarmctl engage); "
                "swarmctl serve starts engagements over REST"
            )
        if self.flying:
            raise StartRefused(f"an engagement is already {self.state}: stop it first")
        plan = self.launcher.plan(req, self.default_scenario)
        scenario = plan.scenario
        try:
            if req.policy is not None:
                record = await policies.select(req.policy, scenario)
            else:
                record = await policies.rebuild_for(scenario)
        except PolicySpecError as exc:
            raise BadPolicy(f"policy: {exc}") from exc
        except HotSwapError as exc:
            raise StartRefused(
                f"the active policy cannot fly {scenario.name}: {exc.reason}"
            ) from exc
        if self.flying:  # another start won the race while the policy was rebuilt
            raise StartRefused(f"an engagement is already {self.state}: stop it first")
        flight = self.launcher.fly(plan, record.policy, self.on_event, self.on_start)
        self.result, self.stop_reason = None, None
        self._starting_policy = record.name
        self.events.clear()
        self.scenario_label = scenario.label
        self._running_scenario = scenario
        task: asyncio.Task[EngagementResult] = asyncio.create_task(
            flight, name=f"engagement:{scenario.name}"
        )
        self.track(task)
        return self.info()

    async def stop(self, reason: str = "stopped over REST") -> EngagementInfo:
        """Cancel the flight; it holds every pursuer it commanded before it ends."""
        task = self._task
        if task is None or task.done():
            raise NoEngagement("no engagement is flying")
        self.stop_reason = reason
        self.state = "stopping"
        task.cancel()
        await asyncio.wait({task})
        return self.info()


def _row(a: np.ndarray) -> list[float]:
    return [round(float(x), 3) for x in a]
