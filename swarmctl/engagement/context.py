"""What the engagement's phases (take-off, link health) may use of the engagement.

:class:`~swarmctl.engagement.lifecycle.Engagement` owns the phases and satisfies this
protocol; the phases know it only through it, so the lifecycle imports them and nothing
imports the lifecycle back (no cycle, even for the type checker).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Protocol

from swarmcore.scenario import Scenario
from swarmctl.bridge import Bridge
from swarmctl.controller import Controller
from swarmctl.engagement.result import EngagementConfig, Outcome
from swarmctl.registry import Registry, Vehicle
from swarmctl.telemetry import TelemetryStore

__all__ = ["EngagementContext"]


class EngagementContext(Protocol):
    b: Bridge
    cfg: EngagementConfig
    sc: Scenario
    ctl: Controller
    reg: Registry
    tel: TelemetryStore
    p_index: dict[int, int]
    commanded: set[int]
    outcome: Outcome | None

    @property
    def team(self) -> set[int]: ...

    def event(self, kind: str, sysid: int | None, text: str) -> None: ...

    def finish(self, outcome: Outcome, reason: str) -> None: ...

    def release(self, v: Vehicle, why: str) -> None: ...

    async def wait_for(
        self, pred: Callable[[], list[int]], timeout_s: float, what: str
    ) -> None: ...

    async def set_mode_retrying(self, v: Vehicle, mode: Any) -> None: ...
