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

import math
import random
import re
from typing import Annotated, Any

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from sitl_mock.clock import ScaledClock

__all__ = ["FaultConfig", "FaultInjector", "GpsGlitch", "KillWindow"]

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


class FaultCounters:
    """What the injector did; every dropped or delayed datagram is counted once."""

    def __init__(self) -> None:
        self.lost_rx = 0
        self.lost_tx = 0
        self.delayed_rx = 0
        self.delayed_tx = 0
        self.dead_rx = 0  # messages for a vehicle whose link is dead
        self.dead_tx = 0  # datagrams a dead vehicle did not send

    def as_dict(self) -> dict[str, int]:
        return dict(vars(self))


class FaultInjector:
    """The running side of a :class:`FaultConfig`: a seeded generator and lookups."""

    def __init__(self, config: FaultConfig, seed: int, clock: ScaledClock) -> None:
        self.config = config
        self.clock = clock
        self.counters = FaultCounters()
        self._rng = random.Random(config.seed if config.seed is not None else seed)
        self._loss = config.loss_pct / 100.0
        self._kills: dict[int, list[KillWindow]] = {}
        for w in config.kill:
            self._kills.setdefault(w.system_id, []).append(w)
        # One seeded direction per glitch, drawn up front so it does not depend on
        # how much traffic went before.
        self._glitches: dict[int, list[tuple[GpsGlitch, float, float]]] = {}
        for g in config.gps_glitch:
            az = self._rng.uniform(0.0, 2.0 * math.pi)
            de, dn = g.offset_m * math.cos(az), g.offset_m * math.sin(az)
            self._glitches.setdefault(g.system_id, []).append((g, de, dn))
        self.refuse_modes = frozenset(config.refuse_modes)
        self._last_due: dict[object, float] = {}

    # ------------------------------------------------------------ links
    def lose(self) -> bool:
        return self._loss > 0.0 and self._rng.random() < self._loss

    def delay_wall_s(self, channel: object = None, now_wall_s: float = 0.0) -> float:
        """The next datagram's delay in wall seconds (0: none), drawn in simulated time.

        ``channel`` (a link and direction) and ``now_wall_s`` (the loop's time): without
        ``reorder``, a datagram is never due before the previous one of its channel.
        """
        c = self.config
        if c.latency_ms <= 0.0 and c.jitter_ms <= 0.0:
            return 0.0
        jitter = self._rng.uniform(-c.jitter_ms, c.jitter_ms) if c.jitter_ms > 0 else 0.0
        delay = self.clock.wall_delay(max(0.0, c.latency_ms + jitter) / 1000.0)
        if c.reorder or channel is None:
            return delay
        # Strictly after the previous one: the loop's timer heap does not keep ties in order.
        due = max(now_wall_s + delay, self._last_due.get(channel, -1.0) + 1e-6)
        self._last_due[channel] = due
        return due - now_wall_s

    # ------------------------------------------------------------ vehicles
    def add_kill(self, window: KillWindow) -> None:
        """A dead-link window added while running (a bench's "lost at t = 10 s of the
        engagement", whose start the mock cannot know in advance)."""
        self._kills.setdefault(window.system_id, []).append(window)

    def dead(self, system_id: int, t_s: float) -> bool:
        windows = self._kills.get(system_id)
        return windows is not None and any(w.active(t_s) for w in windows)

    def glitch_enu_m(self, system_id: int, t_s: float) -> tuple[float, float] | None:
        """The horizontal offset (east, north) a vehicle reports now, if any."""
        found = None
        for g, de, dn in self._glitches.get(system_id, ()):
            if g.active(t_s):
                e0, n0 = found or (0.0, 0.0)
                found = (e0 + de, n0 + dn)
        return found

    def rate_factor(self, t_s: float) -> float:
        c = self.config
        return c.telemetry_rate_factor if t_s >= c.telemetry_rate_from_s else 1.0
