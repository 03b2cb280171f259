"""How ``swarmctl serve`` flies one engagement when REST asks for it.

:class:`SpecLauncher` holds serve's :class:`~swarmctl.spec.EngagementSpec` (built from
``swarmctl.toml``); each start request's keys overlay it (:meth:`SpecLauncher.plan`),
validated by the same model and checks as ``engage``'s flags, before anything flies (400
naming the key). Whether the engagement flies the embedded mock or the configured links
is the spec's ``vehicles.connect``; :func:`~swarmctl.flight.fly` flies either.

With ``record_dir`` set every engagement leaves a flight record in its own folder
``<record_dir>/<UTC time>-<scenario>/``: the .tlog (every frame, as it is flown), then
``result.json`` and ``trajectory.png`` when it ends, also when it ends by SIGTERM.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from collections.abc import AsyncIterator, Callable, Sequence
from pathlib import Path
from typing import Any, Literal

from policy.base import Policy
from swarmcore.scenario import Scenario
from swarmctl.api.host import HostError
from swarmctl.api.models import StartEngagement
from swarmctl.engagement import EngagementConfig, EngagementResult, Event
from swarmctl.safety import SafetyConfig
from swarmctl.spec import Engagement, EngagementSpec, SpecError

__all__ = [
    "BadStartRequest",
    "EmbeddedLauncher",
    "SpecLauncher",
    "embedded_launcher",
    "links_launcher",
]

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
    """The start request cannot fly: a setting the scenario cannot take, faults with
    real vehicles, an unknown scenario or policy (400)."""

    status_code = 400
    code = "bad_settings"


class SpecLauncher:
    """Flies each engagement of ``swarmctl serve`` (see the module doc).

    ``base``: serve's spec, which a start request's keys overlay. ``config``: the
    lifecycle's timeouts (tests shorten them; None: from each plan).
    ``last_mock_counters``: the embedded mock's counters at the end of the latest
    engagement (its fault counters: datagrams lost, delayed, ...).
    """

    def __init__(self, base: EngagementSpec, *, config: EngagementConfig | None = None) -> None:
        self.base = base
        self.config = config
        self.last_mock_counters: dict[str, Any] | None = None

    @property
    def embedded(self) -> bool:
        return self.base.vehicles.embedded

    def plan(self, request: StartEngagement | None, default: Scenario | None = None) -> Engagement:
        """The engagement ``request`` asks for over serve's spec, resolved; a
        :class:`BadStartRequest` naming the request's key otherwise (nothing changes)."""
        req = request or StartEngagement()
        try:
            spec = EngagementSpec.build(req.overrides(), base=self.base)
            same = default is not None and spec.scenario == self.base.scenario
            plan = spec.resolve(default if same else None)
        except SpecError as exc:
            raise BadStartRequest(exc.render()) from None
        if not plan.safety.enabled:
            log.warning(
                "SAFETY LAYER OFF for this %s engagement: no geofence, no pursuer separation",
                plan.scenario.name,
            )
        return plan

    async def fly(
        self,
        plan: Engagement,
        policy: Policy,
        on_event: Callable[[Event], None],
        on_start: Callable[..., None],
    ) -> EngagementResult:
        from swarmctl.flight import fly

        mock: list[Any] = []

        def started(bridge: Any, sitl: Any = None) -> None:
            if sitl is not None:
                mock.append(sitl)
            on_start(bridge, sitl)

        ids = (plan.pursuer_ids, plan.target_ids)
        try:
            async with _flight_record(plan.spec.record_dir, plan.scenario, ids) as (rec, out):
                result = await fly(
                    plan,
                    policy,
                    recorder=rec,
                    on_event=on_event,
                    on_start=started,
                    config=self.config,
                )
                out.append(result)
                return result
        finally:
            if mock:
                self.last_mock_counters = mock[0].counters()


#: serve's launcher against the embedded mock (the name tests and benches use)
EmbeddedLauncher = SpecLauncher


def embedded_launcher(
    *,
    speedup: float | Literal["max"] = 1.0,
    rate_hz: float | None = None,
    config: EngagementConfig | None = None,
    record_dir: Path | None = None,
    safety: SafetyConfig | None = None,
) -> SpecLauncher:
    """A launcher flying the embedded mock with these settings (the spec's defaults
    otherwise)."""
    spec: dict[str, Any] = {"speedup": speedup, "rate_hz": rate_hz, "record_dir": record_dir}
    if safety is not None:
        spec["safety"] = safety
    return SpecLauncher(EngagementSpec.build({k: v for k, v in spec.items() if v is not None}),
                        config=config)


def links_launcher(
    urls: Sequence[str],
    *,
    live: bool,
    rate_hz: float | None = None,
    takeoff: bool = False,
    config: EngagementConfig | None = None,
) -> SpecLauncher:
    """A launcher flying the vehicles at ``urls`` (arming them only when ``live``)."""
    vehicles = {"connect": list(urls), "live": live, "takeoff": takeoff}
    spec: dict[str, Any] = {"vehicles": vehicles}
    if rate_hz is not None:
        spec["rate_hz"] = rate_hz
    return SpecLauncher(EngagementSpec.build(spec), config=config)
