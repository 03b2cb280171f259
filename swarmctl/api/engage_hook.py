"""``swarmctl engage --api HOST:PORT --token T --mqtt URL``: the control plane beside one
engagement.

The engage command wraps its flight in :func:`with_control_plane`; its ``on_event`` and
``on_start`` hooks are chained to the :class:`~swarmctl.api.host.EngagementHost`, and the
flight runs as a task the host tracks (:func:`fly_tracked`), so ``POST
/engagements/current/stop`` ends the engagement (holding every pursuer) while the
process goes on to print its summary. Without ``--api`` and ``--mqtt`` all of this is a
pass-through.
"""

from __future__ import annotations

import asyncio
from collections.abc import Awaitable, Callable, Coroutine
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, TypeVar

from swarmctl.api.bind import check_bind, parse_api_address
from swarmctl.engagement import EngagementResult, Event

if TYPE_CHECKING:  # the control plane's modules load only when --api/--mqtt ask for it
    from policy.base import Policy
    from swarmcore.scenario import Scenario
    from swarmctl.api.host import EngagementHost
    from swarmctl.api.plane import ControlPlane

__all__ = ["EngageControlPlane", "check_options", "fly_tracked", "with_control_plane"]

T = TypeVar("T")


def check_options(api: str | None, token: str | None, mqtt: str | None) -> dict[str, Any]:
    """Validate ``--api/--token/--mqtt`` up front; ValueError with the reason."""
    import os

    token = token or os.environ.get("SWARMCTL_TOKEN") or None
    opts: dict[str, Any] = {"api": None, "token": token, "mqtt": mqtt}
    if api is not None:
        host, port = parse_api_address(api)
        check_bind(host, token)  # BindRefused is a ValueError
        opts["api"] = (host, port)
    if mqtt is not None:
        from swarmctl.mqtt import parse_mqtt_url

        parse_mqtt_url(mqtt)
    return opts


@dataclass
class EngageControlPlane:
    host: EngagementHost
    plane: ControlPlane

    def chain_event(self, inner: Callable[[Event], None] | None) -> Callable[[Event], None]:
        def on_event(ev: Event) -> None:
            if inner is not None:
                inner(ev)
            self.host.on_event(ev)

        return on_event

    def chain_start(self, inner: Callable[..., None]) -> Callable[..., None]:
        def on_start(bridge: Any, sitl: Any = None) -> None:
            self.host.on_start(bridge, sitl)
            inner(bridge, sitl)

        return on_start


async def fly_tracked(
    cp: EngageControlPlane | None, flight: Coroutine[Any, Any, EngagementResult]
) -> EngagementResult:
    """Run ``flight`` as a task the host can stop; the result either way."""
    if cp is None:
        return await flight
    task = asyncio.create_task(flight, name="engage-flight")
    cp.host.track(task)
    try:
        await asyncio.wait({task})
    except asyncio.CancelledError:
        # Ctrl-C cancels the command's main task, not the flight: pass it on and wait for
        # the holds, as run_engagement does when it is the main task itself.
        task.cancel()
        await asyncio.wait({task})
        current = asyncio.current_task()
        if current is not None:
            current.uncancel()
    if task.cancelled():  # stopped before the bridge was even up: nothing was commanded
        return EngagementResult(
            scenario=cp.host.scenario.label,
            policy=cp.plane.policies.current.name,
            outcome="aborted",
            reason=cp.host.stop_reason or "cancelled before the engagement started",
        )
    result = task.result()
    if cp.host.stop_reason:  # the engagement's own words would be "interrupted (Ctrl-C)"
        result.reason = cp.host.stop_reason
    return result


async def with_control_plane(
    opts: dict[str, Any],
    scenario: Scenario,
    policy: Policy,
    spec: str,
    run: Callable[[EngageControlPlane | None], Awaitable[T]],
    *,
    fleet: str = "default",
) -> T:
    """``run(cp)`` inside a control plane when ``opts`` asks for one, else ``run(None)``."""
    if opts.get("api") is None and opts.get("mqtt") is None:
        return await run(None)
    from swarmctl.api.host import EngagementHost
    from swarmctl.api.plane import ControlPlane, ControlPlaneConfig
    from swarmctl.hotswap import record_for

    api = opts.get("api")
    cfg = ControlPlaneConfig(
        api_host=api[0] if api else "127.0.0.1",
        api_port=api[1] if api else None,
        token=opts.get("token"),
        mqtt_url=opts.get("mqtt"),
        fleet=fleet,
    )
    host = EngagementHost(scenario)
    async with ControlPlane(host, record_for(policy, spec, scenario), cfg) as plane:
        return await run(EngageControlPlane(host, plane))
