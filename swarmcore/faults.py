"""Faults the mock SITL injects: what a radio link and a vehicle do to a ground station.

:class:`FaultConfig` is the validated description (pydantic: ``swarmctl sitl`` flags,
``engage`` and config files build the same object); :class:`FaultInjector` applies it
in the running mock with its own seeded generator. Every time is simulated seconds
since the mock started (``MockSitl.sim_time_s``); latencies are simulated milliseconds,
scheduled on the shared clock with ``loop.call_later`` (nothing blocks).

- ``loss_pct``: each datagram, in and out and per destination, lost with this chance;
- ``latency_ms`` ± ``jitter_ms`` (uniform): every datagram delayed, each direction;
  datagrams keep their order on each link and direction (a radio link is a FIFO)
  unless ``reorder`` lets the jitter reorder them (as netem does);
- ``telemetry_rate_factor`` from ``telemetry_rate_from_s``: every stream except
  HEARTBEAT at this fraction of its rate (a congested or degraded link);
- ``kill``: a vehicle's links go dead (nothing in, nothing out) from ``start_s`` until
  ``end_s`` (None: for good); the vehicle flies on, and its own failsafes act;
- ``refuse_modes``: these pursuers answer every mode change with the autopilot's
  refusal (PX4 TEMPORARILY_REJECTED, ArduPilot FAILED);
- ``gps_glitch``: from ``start_s`` (until ``end_s``) the vehicle *reports* a position
  shifted horizontally by ``offset_m`` in a seeded direction; where it flies is unchanged.
"""

from __future__ import annotations

import re
from typing import Annotated, Any

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

__all__ = ["FaultConfig", "GpsGlitch", "KillWindow"]

_WINDOW = r"(?P<sid>\d+)@(?P<start>[0-9.]+)(?:-(?P<end>[0-9.]+))?"
_KILL_RE = re.compile(rf"^{_WINDOW}$")
_GLITCH_RE = re.compile(rf"^{_WINDOW}:(?P<m>-?[0-9.]+)$")

SysId = Annotated[int, Field(ge=1, le=255)]
SimSeconds = Annotated[float, Field(ge=0.0, allow_inf_nan=False)]


class _Window(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    system_id: SysId = Field(description="The vehicle's MAVLink system id.")
    start_s: SimSeconds = Field(description="Simulated seconds since the mock started.")
    end_s: SimSeconds | None = Field(default=None, description="When it ends; None: never.")

    @model_validator(mode="after")
    def _ordered(self) -> _Window:
        if self.end_s is not None and self.end_s <= self.start_s:
            raise ValueError(f"end_s {self.end_s} must be after start_s {self.start_s}")
        return self

    def active(self, t_s: float) -> bool:
        return t_s >= self.start_s and (self.end_s is None or t_s < self.end_s)


class KillWindow(_Window):
    """A vehicle's links dead during ``[start_s, end_s)``. Text form ``SYSID@S[-S]``."""

    @classmethod
    def parse(cls, text: str) -> KillWindow:
        m = _KILL_RE.match(text.strip())
        if m is None:
            raise ValueError(f"{text!r} is not SYSID@SECONDS[-SECONDS] (e.g. 2@10-25)")
        return cls(system_id=int(m["sid"]), start_s=float(m["start"]), end_s=_opt(m["end"]))


class GpsGlitch(_Window):
    """A reported position jump. Text form ``SYSID@S[-S]:METERS``."""

    offset_m: float = Field(gt=0.0, le=100_000.0, description="Horizontal jump, metres.")

    @classmethod
    def parse(cls, text: str) -> GpsGlitch:
        m = _GLITCH_RE.match(text.strip())
        if m is None:
            raise ValueError(f"{text!r} is not SYSID@SECONDS[-SECONDS]:METERS (e.g. 3@15:40)")
        return cls(
            system_id=int(m["sid"]),
            start_s=float(m["start"]),
            end_s=_opt(m["end"]),
            offset_m=float(m["m"]),
        )


def _opt(text: str | None) -> float | None:
    return None if text is None else float(text)


class FaultConfig(BaseModel):
    """Every fault of the mock; the default injects none."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    loss_pct: float = Field(
        default=0.0,
        ge=0.0,
        le=100.0,
        allow_inf_nan=False,
        description="Datagram loss, each direction.",
    )
    latency_ms: float = Field(
        default=0.0,
        ge=0.0,
        le=10_000.0,
        allow_inf_nan=False,
        description="One-way delay, simulated.",
    )
    jitter_ms: float = Field(
        default=0.0, ge=0.0, le=10_000.0, allow_inf_nan=False, description="Uniform ± on the delay."
    )
    reorder: bool = Field(default=False, description="Let jitter reorder datagrams.")
    telemetry_rate_factor: float = Field(
        default=1.0,
        gt=0.0,
        le=1.0,
        allow_inf_nan=False,
        description="Fraction of each stream's rate.",
    )
    telemetry_rate_from_s: SimSeconds = Field(default=0.0, description="When the rate drop starts.")
    kill: tuple[KillWindow, ...] = Field(default=(), description="Vehicles whose links go dead.")
    refuse_modes: tuple[SysId, ...] = Field(
        default=(), description="Pursuers refusing mode changes."
    )
    gps_glitch: tuple[GpsGlitch, ...] = Field(default=(), description="Reported position jumps.")
    seed: int | None = Field(default=None, description="The faults' own seed; None: the mock's.")

    @field_validator("kill", mode="before")
    @classmethod
    def _kill_text(cls, v: Any) -> Any:
        return _texts(v, KillWindow)

    @field_validator("gps_glitch", mode="before")
    @classmethod
    def _glitch_text(cls, v: Any) -> Any:
        return _texts(v, GpsGlitch)

    @property
    def active(self) -> bool:
        return self != FaultConfig(seed=self.seed)

    def system_ids(self) -> set[int]:
        """Every system id a fault names (the mock checks they exist)."""
        return {w.system_id for w in (*self.kill, *self.gps_glitch)} | set(self.refuse_modes)


def _texts(v: Any, kind: type[KillWindow] | type[GpsGlitch]) -> Any:
    """Config files and flags may write windows as text (``"2@10-25"``)."""
    if isinstance(v, str):
        v = [v]
    if isinstance(v, list | tuple):
        return [kind.parse(x) if isinstance(x, str) else x for x in v]
    return v


