"""Launchers for ``swarmctl serve``: how one engagement is flown when REST asks for it.

- :func:`embedded_launcher`: against a fresh embedded mock SITL on loopback (the default);
- :func:`links_launcher`: over configured MAVLink links to real vehicles (or SITL), which
  arms and switches modes only when ``live`` is set.

Each engagement's safety settings and (embedded only) mock faults are serve's config with
the start request's keys over it, validated when the request arrives (400 naming the key
and its bound), before anything flies.

With a ``record_dir`` every engagement leaves a flight record in its own folder
``<record_dir>/<UTC time>-<scenario>/``: the .tlog (every frame, as it is flown), then
``result.json`` and ``trajectory.png`` when it ends, also when it ends by SIGTERM.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from collections.abc import AsyncIterator, Callable, Coroutine, Sequence
from pathlib import Path
from typing import Any

from policy.base import Policy
from swarmcore.clock import ScaledClock
from swarmcore.faults import FaultConfig
from swarmcore.scenario import Scenario
from swarmctl.api.host import HostError, Launcher
from swarmctl.api.models import StartEngagement
from swarmctl.engagement import EngagementConfig, EngagementResult, Event, run_engagement
from swarmctl.safety import SafetyConfig

__all__ = ["BadStartRequest", "EmbeddedLauncher", "embedded_launcher", "links_launcher"]

log = logging.getLogger(__name__)


@contextlib.asynccontextmanager
async def _flight_record(
    record_dir: Path | None, scenario: Scenario, ids: tuple[list[int], list[int]]
) -> AsyncIterator[tuple[Any, list[EngagementResult]]]:
    """``(recorder, results)``: the .tlog writer (or None); the result is written on exit."""
    if record_dir is None:
        yield None, []
        return
    from swarmctl.record import TlogWriter, write_record

    stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
    folder = record_dir / f"{stamp}-{scenario.name}"
    folder.mkdir(parents=True, exist_ok=True)
    tlog = TlogWriter(folder / "engagement.tlog")
    results: list[EngagementResult] = []
    try:
        yield tlog, results
    finally:
        tlog.close()
        if results:
            # matplotlib takes a while: off the loop, where the API still answers
            await asyncio.to_thread(write_record, folder, results[0], *ids)


class BadStartRequest(HostError):
    """The start request's safety settings or faults cannot fly this scenario (400)."""

    status_code = 400
    code = "bad_settings"


def _settings(
    scenario: Scenario,
    request: StartEngagement | None,
    safety: SafetyConfig | None,
    faults: FaultConfig | None,
    *,
    embedded: bool,
) -> tuple[SafetyConfig, FaultConfig | None]:
    """This engagement's safety settings and faults: the request's keys over the
    launcher's (serve's config), validated by the builders ``engage`` uses."""
    from swarmctl.faults_cli import FaultOptionError, build_faults, build_safety

    req = request or StartEngagement()
    try:
        safe = build_safety(
            req.overrides("safety"), scenario, names=lambda k: f"safety.{k}", base=safety
        )
        flt = faults
        asked = req.overrides("faults")
        if asked or faults is not None:
            flt = build_faults(
                asked,
                embedded=embedded,
                scenario=scenario,
                names=lambda k: f"faults.{k}",
                base=faults,
                where="vehicles.connect (real vehicles)",
            )
    except FaultOptionError as exc:
        raise BadStartRequest(str(exc)) from None
    if not safe.enabled:
        log.warning(
            "SAFETY LAYER OFF for this %s engagement: no geofence, no pursuer separation",
            scenario.name,
        )
    return safe, flt


class EmbeddedLauncher:
    """Flies each engagement against a fresh embedded mock SITL (see the module doc).

    ``safety`` and ``faults``: serve's settings, which a start request's keys overlay.
    ``last_mock_counters``: the mock's :meth:`~sitl_mock.mavlink.MockSitl.counters` at
    the end of the latest engagement (its fault counters: datagrams lost, delayed, ...).
    """

    def __init__(
        self,
        *,
        speedup: float = 1.0,
        rate_hz: float | None = None,
        config: EngagementConfig | None = None,
        record_dir: Path | None = None,
        signing_key: bytes | None = None,
        safety: SafetyConfig | None = None,
        faults: FaultConfig | None = None,
    ) -> None:
        self.speedup = speedup
        self.rate_hz = rate_hz
        self.config = config
        self.record_dir = record_dir
        self.signing_key = signing_key
        self.safety = safety
        self.faults = faults
        self.last_mock_counters: dict[str, Any] | None = None

    def __call__(
        self,
        scenario: Scenario,
        policy: Policy,
        seed: int,
        on_event: Callable[[Event], None],
        on_start: Callable[..., None],
        request: StartEngagement | None = None,
    ) -> Coroutine[Any, Any, EngagementResult]:
        """Checks the request now (a :class:`BadStartRequest`), flies when awaited."""
        safety, faults = _settings(scenario, request, self.safety, self.faults, embedded=True)
        return self._fly(scenario, policy, seed, on_event, on_start, safety, faults)

    async def _fly(
        self,
        scenario: Scenario,
        policy: Policy,
        seed: int,
        on_event: Callable[[Event], None],
        on_start: Callable[..., None],
        safety: SafetyConfig,
        faults: FaultConfig | None,
    ) -> EngagementResult:
        from swarmctl.embedded import fly_embedded
        from swarmctl.registry import default_roster

        mock: list[Any] = []

        def started(bridge: Any, sitl: Any) -> None:
            mock.append(sitl)
            on_start(bridge, sitl)

        ids = default_roster(scenario)
        try:
            async with _flight_record(self.record_dir, scenario, ids) as (rec, out):
                result = await fly_embedded(
                    scenario,
                    policy,
                    seed=seed,
                    speedup=self.speedup,
                    rate_hz=self.rate_hz,
                    config=self.config,
                    recorder=rec,
                    on_event=on_event,
                    on_start=started,
                    signing_key=self.signing_key,
                    faults=faults,
                    safety=safety,
                )
                out.append(result)
                return result
        finally:
            if mock:
                self.last_mock_counters = mock[0].counters()


#: The embedded-mock launcher (the name callers and configs use).
embedded_launcher = EmbeddedLauncher


def links_launcher(
    urls: Sequence[str],
    *,
    live: bool,
    rate_hz: float | None = None,
    pursuer_ids: Sequence[int] | None = None,
    target_ids: Sequence[int] | None = None,
    takeoff: bool = False,
    record_dir: Path | None = None,
    signing_key: bytes | None = None,
    safety: SafetyConfig | None = None,
) -> Launcher:
    def launch(
        scenario: Scenario,
        policy: Policy,
        seed: int,
        on_event: Callable[[Event], None],
        on_start: Callable[..., None],
        request: StartEngagement | None = None,
    ) -> Coroutine[Any, Any, EngagementResult]:
        safe, _ = _settings(scenario, request, safety, None, embedded=False)
        return fly(scenario, policy, seed, on_event, on_start, safe)

    async def fly(
        scenario: Scenario,
        policy: Policy,
        seed: int,
        on_event: Callable[[Event], None],
        on_start: Callable[..., None],
        safe: SafetyConfig,
    ) -> EngagementResult:
        from swarmctl.bridge import Bridge
        from swarmctl.faults_cli import signing_config
        from swarmctl.registry import default_roster

        d_p, d_t = default_roster(scenario)
        ids = (list(pursuer_ids or d_p), list(target_ids or d_t))
        async with _flight_record(record_dir, scenario, ids) as (rec, out):
            bridge = Bridge(
                scenario,
                list(urls),
                policy,
                clock=ScaledClock(1.0),
                rate_hz=rate_hz,
                pursuer_ids=pursuer_ids,
                target_ids=target_ids,
                recorder=rec,
                signing=signing_config(signing_key),
                safety=safe,
            )
            async with bridge:
                on_start(bridge)
                # --takeoff flies to the deployment of the request's seed, as engage does.
                cfg = EngagementConfig(allow_arm=live, takeoff=takeoff, deployment_seed=seed)
                result = await run_engagement(bridge, cfg, on_event=on_event)
            out.append(result)
            return result

    return launch
