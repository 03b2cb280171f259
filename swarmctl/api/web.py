"""The live web view: the page at ``/`` and its server-sent event stream.

The controller's tick is the producer and must not notice the viewers. Its only work
here is :meth:`WebFeed.on_tick`, a tick sink of the
:class:`~swarmctl.api.host.EngagementHost` that drops a reference to the tick's
:class:`~swarmcore.world.TeamState` into a slot: no copy (``team_state`` builds fresh
tensors every tick), no serialisation, no await. :meth:`WebFeed.run`, a coroutine of its
own, wakes at ``rate_hz`` (a few hertz), turns the latest snapshot and the vehicles'
link state into one JSON frame, encodes it once and offers it to every viewer.

A viewer holds at most one pending frame: offering a frame to a viewer that has not
sent the previous one replaces it (a *skip*), so a slow viewer sees fewer frames and
never holds up the feed or the tick. A viewer that skips ``drop_after`` frames in a row
(its connection has stopped draining) is dropped: it gets no more frames and its stream
ends as soon as its connection lets it.

Frames say where every vehicle is (ENU metres), its mode, heartbeat and position age,
whether it is in the team and the setpoint rate it receives; the arena, fence and
capture radius; the engagement's state, outcome and recent events; the loop's figures.
Nothing here mutates anything: the page's buttons use the REST endpoints with the
bearer token.
"""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import json
import logging
import math
import time
from collections.abc import AsyncIterator
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from fastapi import APIRouter, Request
from fastapi.responses import FileResponse, JSONResponse, StreamingResponse
from fastapi.staticfiles import StaticFiles

if TYPE_CHECKING:
    from swarmcore.world import TeamState
    from swarmctl.api.host import EngagementHost
    from swarmctl.bridge import Bridge
    from swarmctl.hotswap import PolicyManager

__all__ = ["STATIC_DIR", "WebFeed", "mount_static", "router"]

log = logging.getLogger(__name__)

STATIC_DIR = Path(__file__).with_name("static")
#: frames per second a viewer gets (at most)
DEFAULT_RATE_HZ = 5.0
#: a viewer that has not taken this many frames in a row is dropped (4 s at 5 Hz)
DEFAULT_DROP_AFTER = 20
#: events a frame carries (the most recent)
FRAME_EVENTS = 40
#: a frame is built in the first part of a control period only: when the next tick is
#: due within this fraction of the period, the frame waits until just after that tick
TICK_GUARD = 0.5
#: the loop's tick latency p99 in a frame is over this many recent ticks
RECENT_TICKS = 500


class _Viewer:
    """One connected page: the latest frame it has not sent yet, and its counters."""

    __slots__ = ("dropped", "pending", "ready", "sent", "skipped", "skipped_in_row")

    def __init__(self) -> None:
        self.pending: bytes | None = None
        self.ready = asyncio.Event()
        self.sent = 0
        self.skipped = 0
        self.skipped_in_row = 0
        self.dropped = False

    def offer(self, frame: bytes) -> None:
        if self.pending is not None:
            self.skipped += 1
            self.skipped_in_row += 1
        else:
            self.skipped_in_row = 0
        self.pending = frame
        self.ready.set()

    def take(self) -> bytes | None:
        frame, self.pending = self.pending, None
        self.ready.clear()
        return frame


@dataclass
class FeedStats:
    frames: int = 0  # frames built (only while someone watches)
    viewers_total: int = 0
    dropped: int = 0  # viewers dropped for not draining
    skipped: int = 0  # frames a slow viewer never got (a newer one replaced them)
    build_ms_max: float = 0.0
    build_ms_total: float = 0.0

    def as_dict(self) -> dict[str, Any]:
        return {
            "frames": self.frames,
            "viewers_total": self.viewers_total,
            "dropped": self.dropped,
            "skipped": self.skipped,
            "build_ms_mean": round(self.build_ms_total / self.frames, 3) if self.frames else None,
            "build_ms_max": round(self.build_ms_max, 3),
        }


class WebFeed:
    """See the module docstring. Runs on the controller's event loop."""

    def __init__(
        self,
        host: EngagementHost,
        policies: PolicyManager,
        *,
        rate_hz: float = DEFAULT_RATE_HZ,
        drop_after: int = DEFAULT_DROP_AFTER,
    ) -> None:
        if not (math.isfinite(rate_hz) and 0 < rate_hz <= 50):
            raise ValueError(f"web view rate must be in (0, 50] Hz, got {rate_hz}")
        if drop_after < 1:
            raise ValueError(f"drop_after must be at least 1 frame, got {drop_after}")
        self.host = host
        self.policies = policies
        self.rate_hz = float(rate_hz)
        self.drop_after = drop_after
        self.viewers: set[_Viewer] = set()
        self.closed = False
        self.stats = FeedStats()
        # The slot the tick fills: (bridge, state, now_s) of the latest tick.
        self._slot: tuple[Bridge, TeamState, float] | None = None
        self._seq = itertools.count(1)
        self._last_rate: tuple[int, int, float, int] | None = None  # bridge id, ticks, t, sent
        self._tick_hz = 0.0
        self._sp_hz = 0.0

    # ------------------------------------------------------------ the hot path
    def on_tick(self, bridge: Bridge, state: TeamState, now_s: float) -> None:
        """The tick sink: keep a reference to the latest snapshot; nothing else."""
        self._slot = (bridge, state, now_s)

    # ------------------------------------------------------------ attach / run
    def attach(self) -> None:
        self.host.tick_sinks.append(self.on_tick)

    def detach(self) -> None:
        with contextlib.suppress(ValueError):
            self.host.tick_sinks.remove(self.on_tick)

    async def run(self) -> None:
        """Build and fan out a frame every ``1 / rate_hz`` while anyone watches."""
        loop = asyncio.get_running_loop()
        next_t = loop.time()
        while True:
            next_t += 1.0 / self.rate_hz
            delay = next_t - loop.time()
            if delay < 0:  # the loop was busy: rejoin the schedule, do not burst
                next_t = loop.time()
                delay = 0.0
            await asyncio.sleep(delay)
            if not self.viewers:
                continue
            try:
                await self._between_ticks()
                self.publish()
            except Exception:  # the view's problem must never reach the engagement
                log.exception("web view frame failed")

    async def _between_ticks(self) -> None:
        """A frame is built in the gap after a tick, never across a tick's wake-up: when
        the next tick is due within ``TICK_GUARD`` of a period, wait until just after
        it (its timer is earlier than ours, so the loop runs the tick first)."""
        slot = self._slot
        if slot is None or slot[0] is not self.host.bridge:
            return
        bridge, _state, t_tick = slot
        clock = bridge.clock
        speedup = getattr(clock, "speedup", None)
        if not isinstance(speedup, float) or not math.isfinite(speedup):
            return  # a virtual (lockstep) clock: no wall-time schedule to keep out of
        period_s = bridge.controller.period_s
        until_s = (t_tick + period_s - clock.now()) / speedup
        if -period_s / speedup < until_s < TICK_GUARD * period_s / speedup:
            await asyncio.sleep(max(until_s, 0.0) + 0.001)

    def publish(self) -> bytes:
        """Build one frame and offer it to every viewer (drop the stalled ones)."""
        t0 = time.perf_counter()
        data = b"data: " + json.dumps(self.frame(), separators=(",", ":")).encode() + b"\n\n"
        self.stats.frames += 1
        for v in list(self.viewers):
            v.offer(data)
            if v.skipped_in_row:
                self.stats.skipped += 1
            if v.skipped_in_row >= self.drop_after:
                self._drop(v)
        build_ms = (time.perf_counter() - t0) * 1e3
        self.stats.build_ms_total += build_ms
        self.stats.build_ms_max = max(self.stats.build_ms_max, build_ms)
        return data

    def close(self) -> None:
        """End every stream (the server is stopping) and refuse new ones."""
        self.closed = True
        for v in list(self.viewers):
            v.dropped = True
            v.ready.set()
        self.viewers.clear()

    def _drop(self, v: _Viewer) -> None:
        log.warning("web view: a viewer took no frame for %d frames: dropped", v.skipped_in_row)
        v.dropped = True
        v.pending = None
        v.ready.set()
        self.viewers.discard(v)
        self.stats.dropped += 1

    async def stream(self, request: Request) -> AsyncIterator[bytes]:
        """One viewer's server-sent events: a frame at once, then the feed's."""
        if self.closed:
            return
        v = _Viewer()
        self.viewers.add(v)
        self.stats.viewers_total += 1
        try:
            yield b"retry: 2000\n\n"
            v.offer(b"data: " + json.dumps(self.frame(), separators=(",", ":")).encode() + b"\n\n")
            while True:
                await v.ready.wait()
                frame = v.take()
                if v.dropped or frame is None:
                    return
                yield frame
                v.sent += 1
        finally:
            self.viewers.discard(v)

    # ------------------------------------------------------------ the frame
    def frame(self) -> dict[str, Any]:
        host = self.host
        slot = self._slot
        bridge = host.bridge
        if slot is not None and bridge is not None and slot[0] is not bridge:
            slot = None  # the previous engagement's last tick, and a new one is up
        if slot is not None:
            bridge = slot[0]  # between engagements: the last one's final picture
        cur = self.policies.current
        out: dict[str, Any] = {
            "seq": next(self._seq),
            "t_unix_s": round(time.time(), 3),
            "engagement": self._engagement(),
            "policy": {"id": cur.id, "name": cur.name, "source": cur.source},
            "events": [e.as_dict() for e in itertools.islice(
                reversed(host.events), FRAME_EVENTS)][::-1],
            "live": slot is not None and slot[0] is host.bridge,
            "arena": None,
            "loop": None,
            "vehicles": [],
        }
        sc = bridge.scenario if bridge is not None else host.scenario
        out["arena"] = _arena(sc, bridge)
        if slot is not None and bridge is not None:
            out["loop"] = self._loop(bridge)
            out["vehicles"] = self._vehicles(bridge, slot[1], slot[2])
        return out

    def _engagement(self) -> dict[str, Any]:
        host = self.host
        ctl = host.controller()
        res = host.result
        finished = host.state == "finished"
        return {
            "state": host.state,
            "scenario": host.scenario_label,
            "policy": ctl.policy.name if ctl is not None else (res.policy if res else None),
            "t_engagement_s": round(ctl.t_engagement_s, 2)
            if ctl is not None and ctl.engaged
            else (round(res.duration_s, 2) if res else None),
            "outcome": (res.outcome if res else "aborted") if finished else None,
            "reason": (host.stop_reason or (res.reason if res else None)) if finished else None,
            "evaders": res.evaders if res and finished else None,
        }

    def _loop(self, bridge: Bridge) -> dict[str, Any]:
        ctl = bridge.controller
        st = ctl.stats
        now = bridge.clock.now()
        key = id(bridge)
        last = self._last_rate
        if last is not None and last[0] == key and now - last[2] >= 0.5:
            dt = now - last[2]
            self._tick_hz = (st.ticks - last[1]) / dt
            self._sp_hz = (st.setpoints_sent - last[3]) / dt
            self._last_rate = (key, st.ticks, now, st.setpoints_sent)
        elif last is None or last[0] != key:
            self._last_rate = (key, st.ticks, now, st.setpoints_sent)
            self._tick_hz = self._sp_hz = 0.0
        recent = list(itertools.islice(reversed(st.latency_ms), RECENT_TICKS))
        return {
            "rate_hz": ctl.rate_hz,
            "tick_hz": round(self._tick_hz, 2),
            "setpoints_hz": round(self._sp_hz, 1),
            "ticks": st.ticks,
            "deadline_misses": st.deadline_misses,
            "overruns": st.overruns,
            "policy_errors": st.policy_errors,
            "latency_ms_p99": round(_p99(recent), 3) if recent else None,
            # The lockstep clock's speedup is inf, which json.dumps writes as Infinity:
            # not JSON, and the page's JSON.parse would drop every frame.
            "speedup": bridge.clock.speedup if math.isfinite(bridge.clock.speedup) else "max",
        }

    def _vehicles(self, bridge: Bridge, state: TeamState, now_s: float) -> list[dict[str, Any]]:
        ctl, tel, reg = bridge.controller, bridge.telemetry, bridge.registry.vehicles
        now = bridge.clock.now()
        streaming = ctl.streaming
        members = getattr(ctl, "members", None)
        out: list[dict[str, Any]] = []
        groups = (
            ("pursuer", bridge.pursuer_ids, state.p_pos[0], state.p_vel[0], state.p_active[0]),
            ("evader", bridge.target_ids, state.e_pos[0], state.e_vel[0], state.e_active[0]),
        )
        for role_i, (role, ids, pos, vel, active) in enumerate(groups):
            pos_l, vel_l, act_l = pos.tolist(), vel.tolist(), active.tolist()
            for i, sysid in enumerate(ids):
                v = reg.get(sysid)
                t_pos = float(tel.t_pos_s[role_i][i])
                t_hb = float(tel.t_hb_s[role_i][i])
                receiving = (
                    role == "pursuer" and v is not None and not v.released
                    and sysid in streaming
                )
                m = members[sysid] if members is not None and role == "pursuer" else None
                out.append({
                    "sysid": sysid,
                    "role": role,
                    "pos_enu_m": [round(x, 2) for x in pos_l[i]] if math.isfinite(t_pos) else None,
                    "vel_enu_m_s": [round(x, 2) for x in vel_l[i]],
                    "active": bool(act_l[i]),
                    # no mode name without an autopilot profile (the mock's targets)
                    "mode": v.mode_name if v is not None and v.autopilot else None,
                    "armed": v.armed if v is not None else None,
                    "released": v.released if v is not None else None,
                    "in_team": bool(ctl.team_mask[i]) if role == "pursuer" else None,
                    # the controller's membership: active, excluded, rejoining, released...
                    "member": str(m.status) if m is not None else None,
                    "member_reason": m.reason if m is not None else None,
                    "hb_age_s": round(now - t_hb, 2) if math.isfinite(t_hb) else None,
                    "pos_age_s": round(now - t_pos, 2) if math.isfinite(t_pos) else None,
                    # every tick sends one setpoint to each pursuer receiving them
                    "setpoint_hz": round(self._tick_hz, 1) if receiving else 0.0,
                })
        return out

    def as_dict(self) -> dict[str, Any]:
        return {"rate_hz": self.rate_hz, "viewers": len(self.viewers), **self.stats.as_dict()}


def _p99(xs: list[float]) -> float:
    """The 99th percentile, interpolated as ``numpy.percentile`` does (a sort of a few
    hundred floats: a tenth of numpy's cost on a list this short)."""
    s = sorted(xs)
    k = (len(s) - 1) * 0.99
    lo = int(k)
    hi = min(lo + 1, len(s) - 1)
    return s[lo] + (s[hi] - s[lo]) * (k - lo)


def _arena(sc: Any, bridge: Bridge | None) -> dict[str, Any]:
    a = sc.arena
    fence_r = fence_lo = fence_hi = None
    if bridge is not None:
        safety = bridge.controller.safety
        if safety.config.enabled:
            fence_r = getattr(safety, "fence_radius_m", None)
            vm = safety.config.vertical_margin_m
            fence_lo, fence_hi = a.alt_min_m + vm, a.alt_max_m - vm
    return {
        "scenario": sc.label,
        "radius_m": a.radius_m,
        "alt_min_m": a.alt_min_m,
        "alt_max_m": a.alt_max_m,
        "fence_radius_m": fence_r,
        "fence_alt_m": [fence_lo, fence_hi] if fence_lo is not None else None,
        "capture_radius_m": sc.capture.radius_m,
        "capture_count": sc.capture.count,
        "dt_s": sc.timing.dt_s,
    }


# ---------------------------------------------------------------- routes
router = APIRouter(tags=["web view"])


@router.get("/", include_in_schema=False)
async def index() -> FileResponse:
    return FileResponse(STATIC_DIR / "index.html", media_type="text/html")


@router.get("/web/stream", include_in_schema=False)
async def stream(request: Request) -> StreamingResponse:
    """Server-sent events: one JSON frame per event, at the feed's rate."""
    feed: WebFeed = request.app.state.web
    return StreamingResponse(
        feed.stream(request),
        media_type="text/event-stream",
        headers={"cache-control": "no-store", "x-accel-buffering": "no"},
    )


@router.get("/web/frame", include_in_schema=False)
async def one_frame(request: Request) -> JSONResponse:
    """The frame a viewer would get now (for scripts and checks)."""
    return JSONResponse(request.app.state.web.frame())


@router.get("/web/feed", include_in_schema=False)
async def feed_stats(request: Request) -> JSONResponse:
    """The feed's counters: viewers, frames, skips, drops."""
    return JSONResponse(request.app.state.web.as_dict())


def mount_static(app: Any) -> None:
    app.mount("/static", StaticFiles(directory=STATIC_DIR), name="static")
