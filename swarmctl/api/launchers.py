"""Launchers for ``swarmctl serve``: how one engagement is flown when REST asks for it.

- :func:`embedded_launcher`: against a fresh embedded mock SITL on loopback (the default);
- :func:`links_launcher`: over configured MAVLink links to real vehicles (or SITL), which
  arms and switches modes only when ``live`` is set.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

from policy.base import Policy
from sitl_mock.clock import ScaledClock
from sitl_mock.scenario import Scenario
from swarmctl.api.host import Launcher
from swarmctl.engagement import EngagementConfig, EngagementResult, Event, run_engagement

__all__ = ["embedded_launcher", "links_launcher"]


def embedded_launcher(
    *, speedup: float = 1.0, rate_hz: float | None = None, config: EngagementConfig | None = None
) -> Launcher:
    async def launch(
        scenario: Scenario,
        policy: Policy,
        seed: int,
        on_event: Callable[[Event], None],
        on_start: Callable[..., None],
    ) -> EngagementResult:
        from swarmctl.embedded import fly_embedded

        return await fly_embedded(
            scenario,
            policy,
            seed=seed,
            speedup=speedup,
            rate_hz=rate_hz,
            config=config,
            on_event=on_event,
            on_start=on_start,
        )

    return launch


def links_launcher(
    urls: Sequence[str],
    *,
    live: bool,
    rate_hz: float | None = None,
    pursuer_ids: Sequence[int] | None = None,
    target_ids: Sequence[int] | None = None,
    takeoff: bool = False,
) -> Launcher:
    async def launch(
        scenario: Scenario,
        policy: Policy,
        seed: int,
        on_event: Callable[[Event], None],
        on_start: Callable[..., None],
    ) -> EngagementResult:
        from swarmctl.bridge import Bridge

        bridge = Bridge(
            scenario,
            list(urls),
            policy,
            clock=ScaledClock(1.0),
            rate_hz=rate_hz,
            pursuer_ids=pursuer_ids,
            target_ids=target_ids,
        )
        async with bridge:
            on_start(bridge)
            cfg = EngagementConfig(allow_arm=live, takeoff=takeoff)
            return await run_engagement(bridge, cfg, on_event=on_event)

    return launch
