"""Simulated time shared by the mock SITL and the bridge: scaled, or virtual in lockstep.

Every periodic task on the engagement path (world steps, telemetry streams, the control
tick, the ground station's heartbeat, command and mode timeouts, fault latencies) reads
``now()`` and waits on the clock (``sleep_until`` on absolute deadlines, ``sleep``,
``timeout``, ``call_later``), never on the wall clock. Two clocks keep that contract:

- :class:`ScaledClock` runs ``speedup`` times faster than the monotonic wall clock (real
  links fly at 1.0). A host too slow for the speedup makes both sides late.
- :class:`VirtualClock` is lockstep, as PX4's lockstep SITL runs with its simulator: time
  stands still while anything is left to do, and jumps to the next deadline only when
  the process is quiescent: no callback ready to run in the event loop, no datagram in
  flight between the lockstep endpoints (the mock's and the bridge's sockets, counted by
  a :class:`DatagramTally` as they are sent and received) and nobody holding the clock.
  Sleepers wake one at a time in (deadline, registration) order, each followed by
  quiescence, so the world step at ``t`` and its telemetry reach the bridge before the
  control tick of ``t`` runs, and its setpoints reach the mock before the step at
  ``t + dt``. Nothing is ever stale because the host is slow, the run goes as fast as
  the CPU allows, and the same seed gives the same engagement. ``max_speedup`` paces
  it: never more than that many simulated seconds per wall second (a test or a viewer
  talking to the engagement in real time), still never stale on a slower host.

When the mock is embedded in ``swarmctl engage``, both sides share one clock object.
"""

from __future__ import annotations

import asyncio
import contextlib
import heapq
import itertools
import logging
import math
import time
import weakref
from collections.abc import AsyncIterator, Callable, Iterator
from typing import Any, Protocol

__all__ = ["Clock", "DatagramTally", "ScaledClock", "TimerHandle", "VirtualClock"]

log = logging.getLogger(__name__)

Address = tuple[str, int]


class TimerHandle(Protocol):
    def cancel(self) -> None: ...


class Clock(Protocol):
    """What the engagement path needs of time (simulated seconds throughout)."""

    #: simulated seconds per wall second (``math.inf`` for the lockstep clock)
    speedup: float

    def now(self) -> float: ...

    def wall_delay(self, sim_seconds: float) -> float: ...

    async def sleep(self, sim_seconds: float, *, min_wall_s: float = 0.0) -> None: ...

    async def sleep_until(self, sim_deadline: float) -> None: ...

    def call_later(self, sim_seconds: float, callback: Callable[..., Any], *args: Any) -> Any: ...

    def timeout(
        self, sim_seconds: float | None, *, min_wall_s: float = 0.0
    ) -> contextlib.AbstractAsyncContextManager[Any]: ...


class ScaledClock:
    """Monotonic simulated seconds since the clock was made, scaled by ``speedup``."""

    lockstep = False

    def __init__(self, speedup: float = 1.0) -> None:
        if not (speedup > 0 and math.isfinite(speedup)):
            raise ValueError(f"speedup must be a positive finite number, got {speedup}")
        self.speedup = float(speedup)
        self._t0 = time.monotonic()

    def now(self) -> float:
        """Simulated seconds since the clock started."""
        return (time.monotonic() - self._t0) * self.speedup

    def wall_delay(self, sim_seconds: float) -> float:
        """Wall-clock seconds that ``sim_seconds`` of simulated time take."""
        return max(0.0, sim_seconds) / self.speedup

    async def sleep(self, sim_seconds: float, *, min_wall_s: float = 0.0) -> None:
        """Sleep ``sim_seconds``; ``min_wall_s``: at least this long on the wall clock (a
        poll at a high speedup must not spin)."""
        await asyncio.sleep(max(self.wall_delay(sim_seconds), min_wall_s))

    async def sleep_until(self, sim_deadline: float) -> None:
        """Sleep until the simulated time reaches ``sim_deadline`` (no-op if past)."""
        delay = self.wall_delay(sim_deadline - self.now())
        if delay > 0:
            await asyncio.sleep(delay)

    def call_later(
        self, sim_seconds: float, callback: Callable[..., Any], *args: Any
    ) -> asyncio.TimerHandle:
        return asyncio.get_running_loop().call_later(
            self.wall_delay(sim_seconds), callback, *args
        )

    def timeout(
        self, sim_seconds: float | None, *, min_wall_s: float = 0.0
    ) -> contextlib.AbstractAsyncContextManager[Any]:
        """``asyncio.timeout`` after ``sim_seconds`` (None: never), at least ``min_wall_s``
        of wall time (a reply's round trip must not be starved by a high speedup)."""
        if sim_seconds is None:
            return asyncio.timeout(None)
        return asyncio.timeout(max(self.wall_delay(sim_seconds), min_wall_s))


class DatagramTally:
    """Datagrams in flight between the lockstep endpoints (registered local addresses).

    A sender calls :meth:`sent` with the destination, a receiver :meth:`received` with
    the source; only traffic between two registered endpoints counts, so a third party
    (a test's pymavlink client) never holds the clock.
    """

    def __init__(self, on_settled: Callable[[], None]) -> None:
        self.endpoints: set[Address] = set()
        self.in_flight = 0
        self.sent_total = 0
        self._on_settled = on_settled

    def add_endpoint(self, address: Address) -> None:
        host, port = str(address[0]), int(address[1])
        self.endpoints.add((host, port))
        if host in ("0.0.0.0", ""):  # bound to every interface: peers see loopback
            self.endpoints.add(("127.0.0.1", port))

    def sent(self, destination: Address) -> None:
        if destination in self.endpoints:
            self.in_flight += 1
            self.sent_total += 1

    def received(self, source: Address) -> None:
        if source in self.endpoints and self.in_flight > 0:
            self.in_flight -= 1
            if self.in_flight == 0:
                self._on_settled()


#: per event loop, the lockstep drivers now in their one pass of the loop: each has one
#: handle in the ready queue that is not work (two clocks in one loop must not take
#: each other for work, or neither would ever advance)
_IN_PASS: weakref.WeakKeyDictionary[asyncio.AbstractEventLoop, int] = weakref.WeakKeyDictionary()


class _Timer:
    """A virtual timer: a sleeper's future or a callback (``cancel`` like asyncio's)."""

    __slots__ = ("args", "callback", "cancelled", "deadline_s")

    def __init__(self, deadline_s: float, callback: Callable[..., Any], args: tuple[Any, ...]):
        self.deadline_s = deadline_s
        self.callback = callback
        self.args = args
        self.cancelled = False

    def cancel(self) -> None:
        self.cancelled = True


class VirtualClock:
    """Lockstep simulated time for an embedded mock and its bridge (one event loop).

    Time starts at 0 and stays there until :meth:`start` (call it once both sides are
    up: setting up sockets takes real time that must not become simulated time). Then a
    driver task advances it as described in the module docstring. ``stall_wall_s``: a
    datagram counted in flight that has not arrived after this much wall time is taken
    as lost (counted in ``lost_datagrams``, logged) so a dropped datagram cannot freeze
    the clock. ``max_speedup``: time never runs ahead of that many simulated seconds
    per wall second since :meth:`start` (None: as fast as the work allows); a host too
    slow for it runs slower, in lockstep all the same. Needs asyncio's own event loop (it
    reads the loop's ready queue).
    """

    lockstep = True
    speedup = math.inf

    def __init__(self, *, stall_wall_s: float = 5.0, max_speedup: float | None = None) -> None:
        if not stall_wall_s > 0:
            raise ValueError(f"stall_wall_s must be positive, got {stall_wall_s}")
        if max_speedup is not None and not (max_speedup > 0 and math.isfinite(max_speedup)):
            raise ValueError(
                f"max_speedup must be a positive finite number or None, got {max_speedup}"
            )
        self.stall_wall_s = stall_wall_s
        self.max_speedup = max_speedup
        self._wall0 = 0.0
        self._now_s = 0.0
        self._heap: list[tuple[int, int, _Timer]] = []
        self._seq = itertools.count()
        self._holds = 0
        self._driver: asyncio.Task[None] | None = None
        self._wake: asyncio.Event | None = None
        self.tally = DatagramTally(self._kick)
        #: how many times time jumped forward, and timers fired
        self.advances = 0
        self.fired = 0
        self.lost_datagrams = 0

    # ------------------------------------------------------------------ reading time
    def now(self) -> float:
        return self._now_s

    def wall_delay(self, sim_seconds: float) -> float:
        """No wall time: simulated time runs as fast as the work allows."""
        return 0.0

    # ------------------------------------------------------------------ waiting
    def call_later(self, sim_seconds: float, callback: Callable[..., Any], *args: Any) -> _Timer:
        """Run ``callback(*args)`` when the virtual time reaches now + ``sim_seconds``."""
        deadline = self._now_s + max(0.0, float(sim_seconds))
        timer = _Timer(deadline, callback, args)
        # Order by whole nanoseconds, then by registration: t0 + k*dt and a sum of k dts
        # are the same instant, and the first to register the instant runs first.
        heapq.heappush(self._heap, (round(deadline * 1e9), next(self._seq), timer))
        self._kick()
        return timer

    async def sleep_until(self, sim_deadline: float) -> None:
        if sim_deadline <= self._now_s:
            return
        fut: asyncio.Future[None] = asyncio.get_running_loop().create_future()
        timer = self.call_later(sim_deadline - self._now_s, _resolve, fut)
        timer.deadline_s = float(sim_deadline)
        try:
            await fut
        finally:
            timer.cancel()

    async def sleep(self, sim_seconds: float, *, min_wall_s: float = 0.0) -> None:
        """Sleep ``sim_seconds`` of virtual time (``min_wall_s`` is for scaled clocks)."""
        if sim_seconds <= 0:
            await asyncio.sleep(0)
            return
        await self.sleep_until(self._now_s + sim_seconds)

    @contextlib.asynccontextmanager
    async def timeout(
        self, sim_seconds: float | None, *, min_wall_s: float = 0.0
    ) -> AsyncIterator[asyncio.Timeout]:
        """``asyncio.timeout`` that expires at now + ``sim_seconds`` of virtual time."""
        async with asyncio.timeout(None) as cm:
            timer = None
            if sim_seconds is not None:
                loop = asyncio.get_running_loop()
                timer = self.call_later(sim_seconds, lambda: cm.reschedule(loop.time()))
            try:
                yield cm
            finally:
                if timer is not None:
                    timer.cancel()

    # ------------------------------------------------------------------ driving
    @contextlib.contextmanager
    def hold(self) -> Iterator[None]:
        """Time stands still inside (real-time work the simulation waits for)."""
        self._holds += 1
        try:
            yield
        finally:
            self._holds -= 1
            self._kick()

    def start(self) -> None:
        """Let time run (in the running loop); idempotent."""
        if self._driver is not None:
            return
        loop = asyncio.get_running_loop()
        if not hasattr(loop, "_ready"):
            raise RuntimeError(
                "the lockstep clock needs asyncio's own event loop (not uvloop): it waits "
                "for the loop's ready queue to empty"
            )
        self._wake = asyncio.Event()
        paced_s = self._now_s / self.max_speedup if self.max_speedup else 0.0
        self._wall0 = time.monotonic() - paced_s
        self._driver = loop.create_task(self._drive(loop), name="virtual-clock")

    async def stop(self) -> None:
        task, self._driver = self._driver, None
        if task is not None:
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await task

    @property
    def running(self) -> bool:
        return self._driver is not None and not self._driver.done()

    def _kick(self) -> None:
        if self._wake is not None:
            self._wake.set()

    async def _quiescent(self, loop: asyncio.AbstractEventLoop) -> None:
        ready = loop._ready  # type: ignore[attr-defined]
        tally = self.tally
        while True:
            if self._holds:
                await self._wait_kick(None)
                continue
            if tally.in_flight:
                if not await self._wait_kick(self.stall_wall_s) and tally.in_flight:
                    log.warning(
                        "lockstep clock: %d datagram(s) in flight for %.1f s: taken as lost",
                        tally.in_flight,
                        self.stall_wall_s,
                    )
                    self.lost_datagrams += tally.in_flight
                    tally.in_flight = 0
                continue
            # One pass of the loop: what ran before us may have scheduled more work.
            _IN_PASS[loop] = _IN_PASS.get(loop, 0) + 1
            try:
                await asyncio.sleep(0)
            finally:
                _IN_PASS[loop] -= 1
            if len(ready) <= _IN_PASS[loop] and not tally.in_flight and not self._holds:
                return

    async def _wait_kick(self, wall_timeout_s: float | None) -> bool:
        assert self._wake is not None  # set by start()
        self._wake.clear()
        try:
            async with asyncio.timeout(wall_timeout_s):
                await self._wake.wait()
        except TimeoutError:
            return False
        return True

    async def _drive(self, loop: asyncio.AbstractEventLoop) -> None:
        heap = self._heap
        while True:
            await self._quiescent(loop)
            while heap and heap[0][2].cancelled:
                heapq.heappop(heap)
            if not heap:
                await self._wait_kick(None)  # nothing scheduled: wait for a sleeper
                continue
            if self.max_speedup is not None and heap[0][2].deadline_s > self._now_s:
                ahead_s = self._wall0 + heap[0][2].deadline_s / self.max_speedup - time.monotonic()
                if ahead_s > 0:  # paced: wait for the wall clock (or new work), look again
                    await self._wait_kick(ahead_s)
                    continue
            timer = heapq.heappop(heap)[2]
            if timer.deadline_s > self._now_s:
                self._now_s = timer.deadline_s
                self.advances += 1
            self.fired += 1
            try:
                timer.callback(*timer.args)
            except Exception:
                log.exception("lockstep clock: a timer callback failed")


def _resolve(fut: asyncio.Future[None]) -> None:
    if not fut.done():
        fut.set_result(None)
