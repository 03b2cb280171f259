"""Launchers for ``swarmctl serve``: how one engagement is flown when REST asks for it.

- :func:`embedded_launcher`: against a fresh embedded mock SITL on loopback (the default);
- :func:`links_launcher`: over configured MAVLink links to real vehicles (or SITL), which
  arms and switches modes only when ``live`` is set.

With a ``record_dir`` every engagement leaves a flight record in its own folder
``<record_dir>/<UTC time>-<scenario>/``: the .tlog (every frame, as it is flown), then
``result.json`` and ``trajectory.png`` when it ends, also when it ends by SIGTERM.
"""

from __future__ import annotations

import asyncio
import contextlib
import time
from collections.abc import AsyncIterator, Callable, Sequence
from pathlib import Path
from typing import Any

from policy.base import Policy
from sitl_mock.clock import ScaledClock
from sitl_mock.scenario import Scenario
from swarmctl.api.host import Launcher
from swarmctl.engagement import EngagementConfig, EngagementResult, Event, run_engagement

__all__ = ["embedded_launcher", "links_launcher"]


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


def embedded_launcher(
    *,
    speedup: float = 1.0,
    rate_hz: float | None = None,
    config: EngagementConfig | None = None,
    record_dir: Path | None = None,
    signing_key: bytes | None = None,
) -> Launcher:
    async def launch(
        scenario: Scenario,
        policy: Policy,
        seed: int,
        on_event: Callable[[Event], None],
        on_start: Callable[..., None],
    ) -> EngagementResult:
        from swarmctl.embedded import fly_embedded
        from swarmctl.registry import default_roster

        async with _flight_record(record_dir, scenario, default_roster(scenario)) as (rec, out):
            result = await fly_embedded(
                scenario,
                policy,
                seed=seed,
                speedup=speedup,
                rate_hz=rate_hz,
                config=config,
                recorder=rec,
                on_event=on_event,
                on_start=on_start,
                signing_key=signing_key,
            )
            out.append(result)
            return result

    return launch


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
) -> Launcher:
    async def launch(
        scenario: Scenario,
        policy: Policy,
        seed: int,
        on_event: Callable[[Event], None],
        on_start: Callable[..., None],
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
            )
            async with bridge:
                on_start(bridge)
                cfg = EngagementConfig(allow_arm=live, takeoff=takeoff)
                result = await run_engagement(bridge, cfg, on_event=on_event)
            out.append(result)
            return result

    return launch
