"""The bridge's clock on real links: simulated time that runs at the vehicles' own rate.

A SITL run faster than real time (ArduPilot's ``--speedup``, PX4's ``PX4_SIM_SPEED_FACTOR``)
stamps its messages with its own boot time, ``time_boot_ms`` (ATTITUDE, GLOBAL_POSITION_INT,
SYSTEM_TIME), and it expects setpoints at its rate in *its* seconds. :class:`VehicleClock` is
a :class:`~swarmcore.clock.ScaledClock` whose speedup is measured from those stamps: per
vehicle, the slope of ``time_boot_ms`` against the local monotonic clock, fitted by least
squares over the last ``window_s`` wall seconds, then again over the half of the samples
that arrived earliest for their stamp (a fit, not the first and last samples, and one that
a burst of datagrams read late on a loaded host does not tilt); the clock runs at the
median over the vehicles. Every wait on the engagement path (the control tick, command timeouts, the
boot wait) is a wait on this clock, so the policy flies at its rate in the vehicles' time.

A change of rate smaller than ``deadband`` (relative) is ignored; a larger one rebases the
clock (``now()`` stays continuous and monotonic, only its slope changes). A vehicle whose
``time_boot_ms`` goes back (a reboot) starts its fit again. The speedup the clock starts
with (``--speedup`` with ``--connect``: what the SITL was started with) holds until the
first fit; a real vehicle measures 1.0. TIMESYNC, which both autopilots answer, would give
the round trip as well; the rate is all the bridge needs.
"""

from __future__ import annotations

import math
import statistics
import time
from collections import deque

import numpy as np

from swarmcore.clock import ScaledClock

__all__ = ["VehicleClock"]

#: the fitted rate is clipped to this range (a SITL at 1000x is beyond any host)
RATE_RANGE = (0.05, 1000.0)


class VehicleClock(ScaledClock):
    """Simulated seconds at the rate of the vehicles' ``time_boot_ms``."""

    def __init__(
        self,
        speedup: float = 1.0,
        *,
        window_s: float = 4.0,
        min_span_s: float = 1.5,
        refit_s: float = 0.5,
        deadband: float = 0.02,
    ) -> None:
        super().__init__(speedup)
        self.initial_speedup = self.speedup
        self.window_s = window_s
        self.min_span_s = min_span_s
        self.refit_s = refit_s
        self.deadband = deadband
        self._t_base = 0.0
        self._wall_base = self._t0
        self._samples: dict[int, deque[tuple[float, float]]] = {}
        self._last_fit: dict[int, float] = {}
        #: the latest fitted rate per vehicle (simulated seconds per wall second)
        self.rates: dict[int, float] = {}
        #: times the clock's rate was changed
        self.rebases = 0

    def now(self) -> float:
        return self._t_base + (time.monotonic() - self._wall_base) * self.speedup

    def observe(self, sysid: int, time_boot_ms: int, wall_s: float | None = None) -> None:
        """A message of ``sysid`` stamped ``time_boot_ms``, received now (or at ``wall_s``,
        monotonic seconds)."""
        wall = time.monotonic() if wall_s is None else wall_s
        boot = time_boot_ms * 1e-3
        dq = self._samples.setdefault(sysid, deque())
        if dq and boot < dq[-1][1] - 0.5:
            dq.clear()  # rebooted
            self.rates.pop(sysid, None)
        dq.append((wall, boot))
        while wall - dq[0][0] > self.window_s:
            dq.popleft()
        if wall - dq[0][0] < self.min_span_s:
            return
        if wall - self._last_fit.get(sysid, -math.inf) < self.refit_s:
            return
        self._last_fit[sysid] = wall
        w = np.fromiter((s[0] for s in dq), float, len(dq))
        b = np.fromiter((s[1] for s in dq), float, len(dq))
        rate = _slope(w, b)
        if rate is None:
            return
        # Refit on the half that arrived earliest for its stamp: a burst of late
        # datagrams (a busy host) says when the bridge read them, not when they were sent.
        late = w - b / max(rate, RATE_RANGE[0])
        early = late <= np.median(late)
        refit = _slope(w[early], b[early]) if early.sum() >= 4 else None
        rate = refit if refit is not None else rate
        lo, hi = RATE_RANGE
        self.rates[sysid] = min(max(rate, lo), hi)
        self._follow(statistics.median(self.rates.values()))

    def _follow(self, rate: float) -> None:
        if abs(rate / self.speedup - 1.0) <= self.deadband:
            return
        wall = time.monotonic()
        self._t_base = self._t_base + (wall - self._wall_base) * self.speedup
        self._wall_base = wall
        self.speedup = rate
        self.rebases += 1

    def summary(self) -> dict[str, object]:
        """For the result: the rate followed, where it started, each vehicle's fit."""
        return {
            "speedup": round(self.speedup, 3),
            "initial_speedup": self.initial_speedup,
            "rates": {str(k): round(v, 3) for k, v in sorted(self.rates.items())},
            "rebases": self.rebases,
        }


def _slope(w: np.ndarray, b: np.ndarray) -> float | None:
    """Least-squares slope of ``b`` against ``w`` (None: no spread in ``w``)."""
    wc = w - w.mean()
    denom = float((wc * wc).sum())
    if denom <= 1e-12:
        return None
    return float((wc * (b - b.mean())).sum()) / denom
