"""The bridge's wiring: links, registry, telemetry and controller for one scenario.

:class:`Bridge` is an async context manager (not reentrant): it opens every link, sends
the ground station's heartbeat at 1 Hz on each (PX4 and ArduPilot drop a GCS they stop
hearing), and runs the control loop in a named task group. The engagement lifecycle
(:mod:`swarmctl.engagement`) and the service (``swarmctl serve``) drive it.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
from collections.abc import Sequence
from typing import Any

from policy.base import Policy
from swarmcore.clock import Clock, ScaledClock
from swarmcore.scenario import Scenario
from swarmcore.signing import SigningConfig
from swarmctl.adsb import AdsbTracker
from swarmctl.controller import Controller
from swarmctl.forward import Forwarder, ForwardUrl
from swarmctl.link import FrameRecorder, MavLink, mavlink2
from swarmctl.registry import Registry, default_roster
from swarmctl.safety import SafetyConfig
from swarmctl.streams import StreamManager
from swarmctl.telemetry import TelemetryStore
from swarmctl.vehicle_clock import VehicleClock

__all__ = ["Bridge"]

log = logging.getLogger(__name__)

MAV_TYPE_GCS = 6
MAV_AUTOPILOT_INVALID = 8


class Bridge:
    """Everything between the policy and the vehicles' MAVLink streams."""

    def __init__(
        self,
        scenario: Scenario,
        urls: Sequence[str],
        policy: Policy,
        *,
        clock: Clock | None = None,
        pursuer_ids: Sequence[int] | None = None,
        target_ids: Sequence[int] | None = None,
        rate_hz: float | None = None,
        stale_after_s: float = 1.0,
        recorder: FrameRecorder | None = None,
        signing: SigningConfig | None = None,
        safety: SafetyConfig | None = None,
        adsb_icao: Sequence[int] | None = None,
        adsb_receivers: Sequence[int] = (),
        forward: Sequence[str | ForwardUrl] = (),
        drag_ff: bool = False,
    ) -> None:
        """``signing``: MAVLink 2 signing on every link (sign out, verify in);
        ``safety``: the safety layer's settings (None: the defaults);
        ``adsb_icao``: track the targets from ADSB_VEHICLE instead of their own telemetry,
        target i being ICAO address ``adsb_icao[i]``, as reported by any pursuer or by a
        ground receiver in ``adsb_receivers`` (system ids);
        ``forward``: other ground stations (``udp:HOST:PORT``) that get every vehicle's
        MAVLink and may send to the vehicles (:mod:`swarmctl.forward`);
        ``drag_ff``: the controller adds the drag it fits to the policy's thrust
        (:mod:`policy.drag_comp`)."""
        if not urls:
            raise ValueError("at least one connection URL is needed")
        self.scenario = scenario
        self.clock = clock or ScaledClock(1.0)
        default_p, default_t = default_roster(scenario)
        self.pursuer_ids = list(pursuer_ids) if pursuer_ids else default_p
        self.target_ids = list(target_ids) if target_ids else default_t
        self.telemetry = TelemetryStore(
            scenario.origin, self.pursuer_ids, self.target_ids, stale_after_s=stale_after_s
        )
        # ADS-B: target i is the aircraft with ICAO address adsb_icao[i] (swarmctl.adsb).
        self.adsb: AdsbTracker | None = None
        if adsb_icao is not None:
            if len(adsb_icao) != len(self.target_ids):
                raise ValueError(
                    f"{len(adsb_icao)} ICAO address(es) for {len(self.target_ids)} target(s)"
                )
            by_target = dict(zip(self.target_ids, adsb_icao, strict=True))
            self.adsb = AdsbTracker(self.telemetry, by_target, receivers=adsb_receivers)
        self.registry = Registry(
            self.pursuer_ids,
            self.target_ids,
            clock=self.clock,
            telemetry=self.telemetry,
            adsb=self.adsb,
        )
        self.links = [
            MavLink(u, self.registry.handle, recorder=recorder, signing=signing) for u in urls
        ]
        self.controller = Controller(
            scenario,
            policy,
            registry=self.registry,
            telemetry=self.telemetry,
            clock=self.clock,
            rate_hz=rate_hz,
            safety=safety,
            drag_ff=drag_ff,
        )
        if isinstance(self.clock, VehicleClock):  # real links: follow the vehicles' time
            self.registry.time_listeners.append(self.clock.observe)
        #: requests every vehicle's streams on its first heartbeat, re-requests short ones
        self.streams = StreamManager(self.registry, self.clock, self.controller.rate_hz)
        # Another GCS watching: its mode requests go to the engagement's event log.
        self.forwarder = (
            Forwarder(forward, self.links, on_mode_request=self._on_mode_request)
            if forward
            else None
        )
        self._stack: contextlib.AsyncExitStack | None = None
        self._tasks: list[asyncio.Task[Any]] = []

    async def __aenter__(self) -> Bridge:
        if self._stack is not None:
            raise RuntimeError("a Bridge is not reentrant")
        stack = contextlib.AsyncExitStack()
        try:
            for link in self.links:
                await stack.enter_async_context(link)
            if self.forwarder is not None:
                await stack.enter_async_context(self.forwarder)
        except BaseException:
            await stack.aclose()
            raise
        self._stack = stack
        tally = getattr(self.clock, "tally", None)
        if tally is not None:
            # The lockstep clock waits for every datagram between its endpoints.
            for link in self.links:
                if link.url.kind != "tcp" and link.local_address is not None:
                    link.tally = tally
                    tally.add_endpoint(link.local_address)
        self.controller.warm_up()
        self._tasks = [
            asyncio.create_task(self._heartbeats(), name="bridge-gcs-heartbeat"),
            asyncio.create_task(self.controller.run(), name="bridge-controller"),
            asyncio.create_task(self.streams.run(), name="bridge-streams"),
        ]
        return self

    async def __aexit__(self, *exc: object) -> None:
        self.controller.stop()
        for t in self._tasks:
            t.cancel()
        for t in self._tasks:
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await t
        await self.streams.aclose()
        if self._stack is not None:
            await self._stack.aclose()
        self._stack = None

    async def _heartbeats(self) -> None:
        hb = mavlink2.MAVLink_heartbeat_message(MAV_TYPE_GCS, MAV_AUTOPILOT_INVALID, 0, 0, 0, 3)
        while True:
            for link in self.links:
                link.send(hb)
            # Simulated time: the mock's GCS-loss timers run on the shared clock too.
            await self.clock.sleep(1.0)

    def link_stats(self) -> dict[str, dict[str, int]]:
        return {str(link.url): link.stats.as_dict() for link in self.links}

    def forward_stats(self) -> dict[str, dict[str, Any]]:
        """Per forward target: frames relayed each way, filtered, unroutable, ..."""
        return self.forwarder.stats() if self.forwarder is not None else {}

    def _on_mode_request(self, sysid: int, text: str) -> None:
        # The release itself follows the vehicle's heartbeat (swarmctl.engagement), as
        # for a pilot on the radio: a refused request releases nothing.
        if self.controller.on_event is not None:
            self.controller.on_event("forward-mode-request", text)
