"""What an engagement is told (:class:`EngagementConfig`) and what it reports: its event
log (:class:`Event`) and its :class:`EngagementResult`."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

from swarmctl.protocol import CommandPolicy

__all__ = ["EngagementConfig", "EngagementResult", "Event", "Outcome"]

Outcome = Literal["captured", "escaped", "timeout", "aborted"]


@dataclass(frozen=True)
class EngagementConfig:
    discover_timeout_s: float = 15.0
    # The boot wait (EKF, position, home), in the vehicles' time: ArduPilot needs about
    # 40 s from power-up to an EKF origin, so the default covers a cold boot.
    position_timeout_s: float = 90.0
    airborne_timeout_s: float = 60.0
    stream_before_s: float = 1.0  # PX4 wants a live setpoint stream before OFFBOARD
    heartbeat_timeout_s: float = 3.0
    mode_retries: int = 2  # extra tries after a TEMPORARILY_REJECTED mode change
    allow_arm: bool = True  # False for real vehicles without --live
    # --takeoff: arm, take off and fly grounded pursuers to their deployment first.
    takeoff: bool = False
    # The deployment the take-off flies to: the scenario's draw for this seed (the one
    # the mock SITL deploys with the same seed), in the bridge's ENU frame.
    deployment_seed: int = 0
    deploy_tolerance_m: float = 5.0  # within this (3D) of its deployment point: there
    takeoff_timeout_s: float = 180.0  # simulated; take-off plus flight to the deployment
    commands: CommandPolicy = field(default_factory=CommandPolicy)

    def __post_init__(self) -> None:
        if not (math.isfinite(self.deploy_tolerance_m) and self.deploy_tolerance_m > 0):
            raise ValueError(f"deploy_tolerance_m must be positive, got {self.deploy_tolerance_m}")
        if not (math.isfinite(self.takeoff_timeout_s) and self.takeoff_timeout_s > 0):
            raise ValueError(f"takeoff_timeout_s must be positive, got {self.takeoff_timeout_s}")


@dataclass(frozen=True)
class Event:
    """``t_s``: the engagement's own clock (0 until it engages); ``t_run_s``: simulated
    (vehicle) seconds since the start-up began, so take-off events are told apart."""

    t_s: float
    kind: str
    sysid: int | None
    text: str
    t_run_s: float = 0.0

    def as_dict(self) -> dict[str, Any]:
        return {
            "t_s": round(self.t_s, 3),
            "t_run_s": round(self.t_run_s, 3),
            "kind": self.kind,
            "sysid": self.sysid,
            "text": self.text,
        }


@dataclass
class EngagementResult:
    scenario: str
    policy: str
    outcome: Outcome = "aborted"
    reason: str = ""
    evaders: list[dict[str, Any]] = field(default_factory=list)
    duration_s: float = 0.0
    loop: dict[str, Any] = field(default_factory=dict)
    events: list[Event] = field(default_factory=list)
    held: list[int] = field(default_factory=list)
    released: list[int] = field(default_factory=list)
    links: dict[str, Any] = field(default_factory=dict)
    registry: dict[str, Any] = field(default_factory=dict)
    telemetry: dict[str, Any] = field(default_factory=dict)
    #: per vehicle, per message: requested and measured rate (swarmctl.streams)
    streams: dict[str, Any] = field(default_factory=dict)
    #: real links: the vehicles' clock the bridge followed (swarmctl.vehicle_clock)
    clock: dict[str, Any] = field(default_factory=dict)
    # (t_s, pursuer ENU (Np, 3), evader ENU (Ne, 3)) per tick of the engagement
    trajectory: list[tuple[float, np.ndarray, np.ndarray]] = field(default_factory=list, repr=False)

    def as_dict(self) -> dict[str, Any]:
        return {
            "scenario": self.scenario,
            "outcome": self.outcome,
            "reason": self.reason,
            "evaders": self.evaders,
            "duration_s": round(self.duration_s, 3),
            "loop": self.loop,
            "policy": self.policy,
            "held": self.held,
            "released": self.released,
            "events": [e.as_dict() for e in self.events],
            "links": self.links,
            "registry": self.registry,
            "telemetry": self.telemetry,
            "streams": self.streams,
            **({"clock": self.clock} if self.clock else {}),
        }
