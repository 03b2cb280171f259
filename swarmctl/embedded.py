"""The embedded default: fly an engagement against the mock SITL on free loopback ports.

The bridge opens its ``udpin`` link on an ephemeral 127.0.0.1 port first, then starts
:class:`~sitl_mock.mavlink.MockSitl` sending to it; both share one clock: a
:class:`~swarmcore.clock.ScaledClock` (``speedup=X`` scales vehicles and bridge alike), or
with ``speedup="max"`` the lockstep :class:`~swarmcore.clock.VirtualClock`: the world steps
only once the control tick's setpoints and the step's telemetry have arrived, as fast as
the CPU allows, and the same seed flies the same engagement.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import Any, Literal

from policy.base import Policy
from sitl_mock.mavlink import MockSitl
from swarmcore.clock import Clock, ScaledClock, VirtualClock
from swarmcore.faults import FaultConfig
from swarmcore.multirotor import AirframeConfig
from swarmcore.scenario import Scenario
from swarmcore.signing import SigningConfig
from swarmctl.adsb import mock_icao
from swarmctl.bridge import Bridge
from swarmctl.engagement import EngagementConfig, EngagementResult, Event, run_engagement
from swarmctl.link import FrameRecorder
from swarmctl.record import TlogWriter
from swarmctl.safety import SafetyConfig

__all__ = ["fly_embedded"]


async def fly_embedded(
    scenario: Scenario,
    policy: Policy,
    *,
    seed: int = 0,
    speedup: float | Literal["max"] = 1.0,
    rate_hz: float | None = None,
    autopilot: Literal["px4", "ardupilot"] = "px4",
    dynamics: Literal["pointmass", "multirotor"] = "pointmass",
    v_top_m_s: float | None = None,
    config: EngagementConfig | None = None,
    recorder: FrameRecorder | None = None,
    on_event: Callable[[Event], None] | None = None,
    on_start: Callable[[Bridge, MockSitl], Any] | None = None,
    pursuer_ids: Sequence[int] | None = None,
    target_ids: Sequence[int] | None = None,
    signing_key: bytes | None = None,
    faults: FaultConfig | None = None,
    start_on_engage: bool = True,
    adsb: bool = False,
    adsb_icao: Sequence[int] | None = None,
    grounded: bool = False,
    safety: SafetyConfig | None = None,
    forward: Sequence[str] = (),
    mock_options: Mapping[str, Any] | None = None,
    drag_ff: bool = False,
) -> EngagementResult:
    """One engagement against a freshly started mock SITL.

    ``speedup``: simulated seconds per wall second, or ``"max"``: lockstep on a virtual
    clock (the clock starts once bridge and mock are up and ``on_start`` has run).

    ``mock_options``: further ``MockSitl`` keywords (tests: stream rates, boot time...).
    ``on_start(bridge, sitl)`` runs once both are up (tests use it to inject faults).
    ``signing_key``: 32 bytes; the bridge and the mock both sign and verify.
    ``faults``: what the mock injects (loss, latency, dead links, ...).
    ``start_on_engage``: the mock's world waits for the first OFFBOARD setpoint, so the
    engagement starts from the scenario's deployment as a batched-world episode does
    (no head start for the evaders while the bridge discovers the fleet).
    ``adsb``: the mock reports its evaders only as ADSB_VEHICLE (from pursuer 1's
    receiver) and the bridge tracks them from those, target j being ICAO
    ``adsb_icao[j]`` (default: the mock's own addresses, in scenario order).
    ``grounded``: the mock's pursuers start landed and disarmed below their deployment
    (``config.takeoff`` flies them up; the evaders wait meanwhile).
    ``safety``: the bridge's safety layer settings (None: the defaults).
    ``forward``: other ground stations (``udp:HOST:PORT``) sharing the fleet
    (:mod:`swarmctl.forward`).
    ``dynamics``: the mock's pursuers fly the point mass or a multirotor
    (:mod:`swarmcore.multirotor`) whose drag makes ``v_top_m_s`` its top speed at the
    tilt limit (None: the scenario's ``v_max_m_s``).
    ``drag_ff``: the bridge cancels the drag it fits (:mod:`policy.drag_comp`).
    """
    signing = SigningConfig(signing_key) if signing_key is not None else None
    clock: Clock = VirtualClock() if speedup == "max" else ScaledClock(float(speedup))
    if isinstance(clock, VirtualClock) and isinstance(recorder, TlogWriter):
        recorder.use_clock(clock.now)  # the same seed, the same file
    bridge = Bridge(
        scenario,
        ["udpin:127.0.0.1:0"],
        policy,
        clock=clock,
        rate_hz=rate_hz,
        recorder=recorder,
        pursuer_ids=pursuer_ids,
        target_ids=target_ids,
        signing=signing,
        adsb_icao=(adsb_icao or mock_icao(scenario.n_evaders)) if adsb else None,
        safety=safety,
        forward=forward,
        drag_ff=drag_ff,
    )
    async with bridge:
        local = bridge.links[0].local_address
        assert local is not None  # set by __aenter__ of a bound datagram endpoint
        async with MockSitl(
            scenario,
            seed=seed,
            clock=clock,
            gcs=("127.0.0.1", local[1]),
            autopilot=autopilot,
            dynamics=dynamics,
            airframe=None if v_top_m_s is None else AirframeConfig(v_top_m_s=v_top_m_s),
            signing_key=signing_key,
            faults=faults,
            start_on_engage=start_on_engage,
            adsb=adsb,
            grounded=grounded,
            **dict(mock_options or {}),
        ) as sitl:
            if on_start is not None:
                res = on_start(bridge, sitl)
                if hasattr(res, "__await__"):
                    await res
            if isinstance(clock, VirtualClock):
                clock.start()
            try:
                return await run_engagement(bridge, config, on_event=on_event)
            finally:
                if isinstance(clock, VirtualClock):
                    await clock.stop()
