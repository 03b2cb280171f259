"""``fly(engagement, policy)``: the one way an :class:`~swarmctl.spec.Engagement` flies.

``swarmctl engage`` and both of ``swarmctl serve``'s launchers call it; the embedded mock
or the spec's links is the spec's choice, not the caller's. The mock SITL is imported only
when the spec asks for it (:mod:`swarmctl.embedded`): a ground station flying real links
never loads the simulator.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from policy.base import Policy
from swarmctl.engagement import EngagementConfig, EngagementResult, Event, run_engagement
from swarmctl.link import FrameRecorder
from swarmctl.spec import Engagement

__all__ = ["engagement_config", "fly"]


def engagement_config(plan: Engagement) -> EngagementConfig:
    """The lifecycle's settings of ``plan``: the embedded mock may always be armed, real
    vehicles only with ``vehicles.live``; take-off flies to the deployment of its seed."""
    veh = plan.spec.vehicles
    return EngagementConfig(
        allow_arm=veh.live or veh.embedded,
        takeoff=veh.takeoff,
        deployment_seed=plan.spec.seed,
        deploy_tolerance_m=veh.deploy_tolerance_m,
    )


async def fly(
    plan: Engagement,
    policy: Policy,
    *,
    recorder: FrameRecorder | None = None,
    on_event: Callable[[Event], None] | None = None,
    on_start: Callable[..., Any] | None = None,
    config: EngagementConfig | None = None,
) -> EngagementResult:
    """Fly ``plan`` with ``policy``; ``on_start(bridge[, sitl])`` runs once it is up.

    ``config``: the lifecycle's timeouts and take-off settings (default:
    :func:`engagement_config` of the plan; tests pass shorter timeouts).
    """
    spec, veh = plan.spec, plan.spec.vehicles
    cfg = config or engagement_config(plan)
    if veh.embedded:
        from swarmctl.embedded import fly_embedded

        return await fly_embedded(
            plan.scenario,
            policy,
            seed=spec.seed,
            speedup=spec.speedup,
            rate_hz=spec.rate_hz,
            autopilot=veh.autopilot,
            dynamics=veh.dynamics,
            v_top_m_s=veh.v_top_m_s,
            config=cfg,
            recorder=recorder,
            on_event=on_event,
            on_start=on_start,
            signing_key=plan.signing_key,
            faults=plan.faults,
            adsb=veh.adsb,
            adsb_icao=plan.adsb_icao,
            grounded=veh.grounded or veh.takeoff,
            safety=plan.safety,
            forward=veh.forward,
            drag_ff=veh.drag_ff_on,
        )
    from swarmcore.signing import SigningConfig
    from swarmctl.bridge import Bridge
    from swarmctl.vehicle_clock import VehicleClock

    bridge = Bridge(
        plan.scenario,
        list(veh.connect),
        policy,
        clock=VehicleClock(float(spec.speedup)),  # follows the vehicles' time_boot_ms
        rate_hz=spec.rate_hz,
        recorder=recorder,
        pursuer_ids=plan.pursuer_ids,
        target_ids=plan.target_ids,
        signing=SigningConfig(plan.signing_key) if plan.signing_key is not None else None,
        adsb_icao=plan.adsb_icao,
        safety=plan.safety,
        forward=veh.forward,
        drag_ff=veh.drag_ff_on,
    )
    async with bridge:
        if on_start is not None:
            res = on_start(bridge)
            if hasattr(res, "__await__"):
                await res
        return await run_engagement(bridge, cfg, on_event=on_event)
