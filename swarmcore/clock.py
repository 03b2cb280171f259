"""Simulated time shared by the mock SITL and the bridge (``--speedup``).

A :class:`ScaledClock` runs ``speedup`` times faster than the monotonic wall clock. Every
periodic task (world steps, telemetry streams, the control tick, timeouts that concern
the vehicles) reads ``now()`` and sleeps with ``sleep_until()`` on absolute simulated
deadlines, so loops do not drift and tests can run minutes of flight in seconds. When the
mock is embedded in ``swarmctl engage``, both sides share one clock object.
"""

from __future__ import annotations

import asyncio
import time

__all__ = ["ScaledClock"]


class ScaledClock:
    """Monotonic simulated seconds since the clock was made, scaled by ``speedup``."""

    def __init__(self, speedup: float = 1.0) -> None:
        if not speedup > 0:
            raise ValueError(f"speedup must be positive, got {speedup}")
        self.speedup = float(speedup)
        self._t0 = time.monotonic()

    def now(self) -> float:
        """Simulated seconds since the clock started."""
        return (time.monotonic() - self._t0) * self.speedup

    def wall_delay(self, sim_seconds: float) -> float:
        """Wall-clock seconds that ``sim_seconds`` of simulated time take."""
        return max(0.0, sim_seconds) / self.speedup

    async def sleep(self, sim_seconds: float) -> None:
        await asyncio.sleep(self.wall_delay(sim_seconds))

    async def sleep_until(self, sim_deadline: float) -> None:
        """Sleep until the simulated time reaches ``sim_deadline`` (no-op if past)."""
        delay = self.wall_delay(sim_deadline - self.now())
        if delay > 0:
            await asyncio.sleep(delay)
