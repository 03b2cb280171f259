"""The mock SITL's fault injector: applies a :class:`~swarmcore.faults.FaultConfig`.

The description (what to inject, validated) is part of the engagement spec and lives in
``swarmcore.faults``; this module is only the running mock's side of it, with its own
seeded generator.
"""

from __future__ import annotations

import math
import random
from collections.abc import Callable, Iterable, Mapping
from typing import Any, TypeVar

import pydantic

from sitl_mock.mavlink.errors import SitlConfigError
from swarmcore.clock import Clock
from swarmcore.faults import FaultConfig, GpsGlitch, KillWindow

T = TypeVar("T")

__all__ = [
    "FaultConfig",
    "FaultCounters",
    "FaultInjector",
    "GpsGlitch",
    "KillWindow",
    "checked_fault_config",
]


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

    def __init__(self, config: FaultConfig, seed: int, clock: Clock) -> None:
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

    def delay_s(self, channel: object = None) -> float:
        """The next datagram's delay in simulated seconds (0: none), from now on the clock.

        ``channel`` (a link and direction): without ``reorder``, a datagram is never due
        before the previous one of its channel.
        """
        c = self.config
        if c.latency_ms <= 0.0 and c.jitter_ms <= 0.0:
            return 0.0
        jitter = self._rng.uniform(-c.jitter_ms, c.jitter_ms) if c.jitter_ms > 0 else 0.0
        delay = max(0.0, c.latency_ms + jitter) / 1000.0
        if c.reorder or channel is None:
            return delay
        now = self.clock.now()
        # Strictly after the previous one: the loop's timer heap does not keep ties in
        # order (a microsecond of wall time; the lockstep clock keeps them in order).
        speedup = self.clock.speedup
        eps = 1e-6 * speedup if math.isfinite(speedup) else 1e-9
        due = max(now + delay, self._last_due.get(channel, -math.inf) + eps)
        self._last_due[channel] = due
        return due - now

    # ------------------------------------------------------------ vehicles
    def add_kill(self, window: KillWindow) -> None:
        """A dead-link window added while running (a bench's "lost at t = 10 s of the
        engagement", whose start the mock cannot know in advance)."""
        self._kills.setdefault(window.system_id, []).append(window)

    def gated(
        self, system_id: int, send: Callable[[T], None], instant_s: Callable[[], float]
    ) -> Callable[[T], None]:
        """``send``, silent (and counted) while ``system_id``'s link is dead at the
        instant ``instant_s()`` (boot seconds) its output is stamped with."""

        def out(item: T) -> None:
            if self.dead(system_id, instant_s()):
                self.counters.dead_tx += 1
                return
            send(item)

        return out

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


def checked_fault_config(
    faults: FaultConfig | Mapping[str, Any] | None,
    pursuer_ids: Iterable[int],
    evader_ids: Iterable[int],
) -> FaultConfig:
    """``faults`` validated against the fleet: every system id named must exist, and only
    pursuers can refuse modes."""
    if faults is None:
        return FaultConfig()
    if not isinstance(faults, FaultConfig):
        try:
            faults = FaultConfig.model_validate(dict(faults))
        except (pydantic.ValidationError, TypeError, ValueError) as exc:
            raise SitlConfigError("faults", faults, str(exc)) from None
    pursuers = set(pursuer_ids)
    known = pursuers | set(evader_ids)
    unknown = sorted(faults.system_ids() - known)
    if unknown:
        raise SitlConfigError("faults", unknown, "no vehicle has these system ids")
    not_pursuers = sorted(set(faults.refuse_modes) - pursuers)
    if not_pursuers:
        raise SitlConfigError("faults.refuse_modes", not_pursuers, "only pursuers take modes")
    return faults
