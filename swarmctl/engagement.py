"""One engagement, start to end, over a :class:`~swarmctl.bridge.Bridge`.

Discover every vehicle (a timeout names the missing system ids), wait for position
estimates and for the pursuers to be airborne, read each pursuer's hover thrust, prepare
ArduPilot (GUID_OPTIONS bit 3, verified, or refuse), stream setpoints, switch to OFFBOARD
/ GUIDED (arming only when allowed), confirm every mode in the heartbeat, engage, judge
captures and escapes from telemetry with the scenario's rules, and at the end (or on
Ctrl-C, or on any failure after the first mode change) command every pursuer the bridge
still controls to hold and confirm it.

A pursuer that leaves OFFBOARD/GUIDED by itself during the engagement (a pilot took
over, a failsafe) is released: no more setpoints, out of the team, an event, and the
bridge never switches it back. A stale pursuer leaves the team until it is fresh again.
"""

from __future__ import annotations

import asyncio
import logging
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
import torch

from sitl_mock.world import TeamState, judge
from swarmctl.autopilots import ArduPilotCopter
from swarmctl.autopilots.ardupilot import GUID_OPTIONS_THRUST_AS_THRUST
from swarmctl.bridge import Bridge
from swarmctl.errors import (
    CommandError,
    CommandRejected,
    DiscoveryTimeout,
    EngagementError,
    ParamError,
    SwarmctlError,
)
from swarmctl.link import LinkEvent
from swarmctl.protocol import (
    MAV_PARAM_TYPE_INT32,
    CommandPolicy,
    arm,
    read_param,
    send_command,
    set_mode,
    set_param,
)
from swarmctl.registry import Vehicle

__all__ = ["EngagementConfig", "EngagementResult", "Event", "run_engagement"]

log = logging.getLogger(__name__)

Outcome = Literal["captured", "escaped", "timeout", "aborted"]
MAV_CMD_NAV_TAKEOFF = 22
MAV_RESULT_TEMPORARILY_REJECTED = 1
AIRBORNE_MIN_UP_M = 5.0


@dataclass(frozen=True)
class EngagementConfig:
    discover_timeout_s: float = 15.0
    position_timeout_s: float = 10.0
    airborne_timeout_s: float = 60.0
    stream_before_s: float = 1.0  # PX4 wants a live setpoint stream before OFFBOARD
    heartbeat_timeout_s: float = 3.0
    mode_retries: int = 2  # extra tries after a TEMPORARILY_REJECTED mode change
    allow_arm: bool = True  # False for real vehicles without --live
    takeoff: bool = False
    commands: CommandPolicy = field(default_factory=CommandPolicy)


@dataclass(frozen=True)
class Event:
    t_s: float
    kind: str
    sysid: int | None
    text: str

    def as_dict(self) -> dict[str, Any]:
        return {
            "t_s": round(self.t_s, 3),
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
        }


class _Engagement:
    def __init__(
        self, bridge: Bridge, cfg: EngagementConfig, on_event: Callable[[Event], None] | None
    ) -> None:
        self.b = bridge
        self.cfg = cfg
        self.sc = bridge.scenario
        self.ctl = bridge.controller
        self.reg = bridge.registry
        self.tel = bridge.telemetry
        self.on_event = on_event
        self.result = EngagementResult(scenario=self.sc.label, policy=self.ctl.policy.name)
        self.p_index = {s: i for i, s in enumerate(bridge.pursuer_ids)}
        self.captured_at: dict[int, float | None] = {s: None for s in bridge.target_ids}
        self.commanded: set[int] = set()  # pursuers we switched (so we must hold them)
        self.team: set[int] = set()
        self.done = asyncio.Event()
        self.outcome: Outcome | None = None
        self._stale_reported: dict[int, float] = {}  # sysid -> when it went stale
        self._rejoining: set[int] = set()  # back from a gap, being switched in again
        self._back_at: dict[int, float] = {}  # sysid -> when it last rejoined
        self._side_tasks: list[asyncio.Task[None]] = []
        self._undermanned_since: float | None = None

    # ------------------------------------------------------------------ events
    def event(self, kind: str, sysid: int | None, text: str) -> None:
        ev = Event(self.ctl.t_engagement_s, kind, sysid, text)
        self.result.events.append(ev)
        log.info("%s %s: %s", kind, sysid if sysid is not None else "-", text)
        if self.on_event is not None:
            self.on_event(ev)

    def on_link(self, ev: LinkEvent) -> None:
        """A tcp link dropped, failed to connect or came back (swarmctl.link)."""
        self.event(f"link-{ev.kind}", None, f"{ev.url}: {ev.text}")

    def finish(self, outcome: Outcome, reason: str) -> None:
        if self.outcome is None:
            self.outcome = outcome
            self.result.reason = reason
            self.done.set()

    # ------------------------------------------------------------------ phases
    async def wait_for(self, pred: Callable[[], list[int]], timeout_s: float, what: str) -> None:
        """Wait until ``pred()`` (the ids still lacking) is empty, or DiscoveryTimeout."""
        clock = self.b.clock
        deadline = clock.now() + timeout_s
        while True:
            lacking = pred()
            if not lacking:
                return
            if clock.now() >= deadline:
                raise DiscoveryTimeout(lacking, timeout_s, what)
            await asyncio.sleep(max(clock.wall_delay(0.1), 0.01))

    async def discover(self) -> None:
        await self.wait_for(self.reg.missing, self.cfg.discover_timeout_s, "heartbeat")
        adsb = self.reg.adsb
        if adsb is not None:
            what = f"ADSB_VEHICLE report ({adsb.describe()})"
            await self.wait_for(adsb.missing, self.cfg.discover_timeout_s, what)
        self.event(
            "discovered",
            None,
            f"{len(self.reg.vehicles)} vehicles: "
            + ", ".join(
                f"{v.sysid}={v.autopilot.name if v.autopilot else '?'}"
                for v in self.reg.vehicles.values()
            )
            + (f"; targets by ADS-B: {adsb.describe()}" if adsb is not None else ""),
        )
        for v in self.reg.pursuers():
            if v.autopilot is None:
                raise EngagementError(
                    f"pursuer {v.sysid} runs autopilot type {v.mav_autopilot}: "
                    "only PX4 and ArduPilot can be flown"
                )
        now = self.b.clock.now
        await self.wait_for(
            lambda: [s for s in self.reg.tracked_ids() if not self.tel.fresh_one(s, now())],
            self.cfg.position_timeout_s,
            "usable position (GLOBAL_POSITION_INT)",
        )

    def _not_airborne(self) -> list[int]:
        out = []
        for v in self.reg.pursuers():
            role, i = 0, self.p_index[v.sysid]
            if not (v.armed and self.tel.pos_enu_m[role][i][2] > AIRBORNE_MIN_UP_M):
                out.append(v.sysid)
        return out

    async def airborne(self) -> None:
        grounded = self._not_airborne()
        if grounded and self.cfg.takeoff:
            if not self.cfg.allow_arm:
                raise EngagementError(f"--takeoff would arm pursuer(s) {grounded}: add --live")
            alt = self.sc.deployment.pursuer_alt_m
            for sysid in grounded:
                v = self.reg.vehicles[sysid]
                self.commanded.add(sysid)
                if not v.armed:
                    await arm(self.reg, v, policy=self.cfg.commands)
                await send_command(
                    self.reg,
                    v,
                    MAV_CMD_NAV_TAKEOFF,
                    (0, 0, 0, math.nan, math.nan, math.nan, alt),
                    policy=self.cfg.commands,
                )
                self.event("takeoff", sysid, f"taking off to {alt:.0f} m")
        elif grounded:
            self.event(
                "waiting",
                None,
                f"pursuers {grounded} are not airborne yet (--takeoff flies them up)",
            )
        await self.wait_for(self._not_airborne, self.cfg.airborne_timeout_s, "airborne state")

    async def hover_thrusts(self) -> None:
        async def one(v: Vehicle) -> None:
            assert v.autopilot is not None  # checked in discover()
            try:
                h = await read_param(self.reg, v, v.autopilot.hover_param, policy=self.cfg.commands)
            except ParamError as exc:
                h = self.sc.pursuer.hover_thrust
                self.event("param", v.sysid, f"{exc}; using the scenario's {h:.3f}")
            if not 0.05 <= h <= 0.95:
                raise EngagementError(
                    f"pursuer {v.sysid}: {v.autopilot.hover_param} = {h} is "
                    "not a plausible hover thrust (0.05..0.95)"
                )
            v.hover_thrust = h
            self.ctl.set_hover_thrust(v.sysid, h)

        await asyncio.gather(*(one(v) for v in self.reg.pursuers()))

    async def prepare_ardupilot(self, v: Vehicle) -> None:
        name = ArduPilotCopter.options_param
        bit = GUID_OPTIONS_THRUST_AS_THRUST
        value = int(await read_param(self.reg, v, name, policy=self.cfg.commands))
        if not value & bit:
            if not self.cfg.allow_arm:
                raise EngagementError(
                    f"pursuer {v.sysid}: {name}={value} lacks bit 3 (thrust as "
                    "thrust); setting it needs --live"
                )
            echoed = int(
                await set_param(
                    self.reg,
                    v,
                    name,
                    value | bit,
                    param_type=MAV_PARAM_TYPE_INT32,
                    policy=self.cfg.commands,
                )
            )
            if not echoed & bit:
                raise EngagementError(
                    f"pursuer {v.sysid}: {name} did not take bit 3 (echoed "
                    f"{echoed}); without it ArduPilot reads thrust as a climb rate"
                )
            self.event("param", v.sysid, f"{name} {value} -> {echoed}")

    async def switch_in(self) -> None:
        pursuers = self.reg.pursuers()
        for v in pursuers:
            if isinstance(v.autopilot, ArduPilotCopter):
                await self.prepare_ardupilot(v)
        if not self.cfg.allow_arm:
            raise EngagementError(
                "refusing to arm or switch modes: these are not the embedded mock's vehicles; "
                "add --live to fly them"
            )
        self.ctl.streaming = {v.sysid for v in pursuers}
        await self.b.clock.sleep(self.cfg.stream_before_s)

        async def one(v: Vehicle) -> int | None:
            assert v.autopilot is not None
            self.commanded.add(v.sysid)
            try:
                for retry in range(self.cfg.mode_retries + 1):
                    try:
                        await set_mode(
                            self.reg, v, v.autopilot.offboard_mode(), policy=self.cfg.commands
                        )
                        break
                    except CommandRejected as exc:
                        # "Temporarily" invites a retry (PX4: no fresh setpoints yet).
                        if exc.result != MAV_RESULT_TEMPORARILY_REJECTED or (
                            retry == self.cfg.mode_retries
                        ):
                            raise
                        await self.b.clock.sleep(max(self.cfg.stream_before_s, 0.5))
                if not v.armed:
                    await arm(self.reg, v, policy=self.cfg.commands)
            except CommandError as exc:
                self.event("mode-failed", v.sysid, str(exc))
                self.ctl.streaming.discard(v.sysid)
                return None
            return v.sysid

        ok = [s for s in await asyncio.gather(*(one(v) for v in pursuers)) if s is not None]
        if len(ok) < self.sc.capture.count:
            raise EngagementError(
                f"only {len(ok)} pursuer(s) entered {pursuers[0].autopilot.offboard_mode().name}"  # type: ignore[union-attr]
                f"; the capture rule needs {self.sc.capture.count}"
            )
        self.team = set(ok)
        for s in ok:
            self.ctl.team_mask[self.p_index[s]] = True
        self.event("engaged", None, f"pursuers {sorted(ok)} under {self.ctl.policy.name}")

    # ------------------------------------------------------------------ flight
    def on_mode(self, v: Vehicle, old: int, new: int) -> None:
        if v.role != "pursuer" or v.sysid not in self.team or v.autopilot is None:
            return
        if self.ctl.engaged and not v.autopilot.is_offboard(new) and self.outcome is None:
            back_s = self.b.clock.now() - self._back_at.get(v.sysid, -math.inf)
            gap = v.sysid in self._stale_reported or back_s < self.cfg.heartbeat_timeout_s
            if gap and v.autopilot.is_hold(new):
                # Its setpoints stopped with its telemetry: this is the vehicle's own
                # offboard-loss failsafe, not a pilot. It rejoins when its link is back.
                self.ctl.team_mask[self.p_index[v.sysid]] = False
                self.event(
                    "failsafe",
                    v.sysid,
                    f"{v.autopilot.mode_name(new)} by its offboard-loss failsafe after a "
                    "telemetry gap: rejoins when its link is back",
                )
                if v.sysid not in self._stale_reported and v.sysid not in self._rejoining:
                    self._start_rejoin(v)
                return
            if v.sysid in self._rejoining:
                return  # the rejoin task watches the mode itself
            self.release(
                v,
                f"left {v.autopilot.mode_name(old)} for {v.autopilot.mode_name(new)}"
                " (pilot or failsafe): released",
            )

    def release(self, v: Vehicle, why: str) -> None:
        v.released = True
        self.team.discard(v.sysid)
        self.ctl.streaming.discard(v.sysid)
        self.ctl.team_mask[self.p_index[v.sysid]] = False
        self.result.released.append(v.sysid)
        self.event("released", v.sysid, why)

    def on_tick(self, state: TeamState, act: torch.Tensor, now_s: float) -> None:
        if not self.ctl.engaged or self.outcome is not None:
            return
        t = self.ctl.t_engagement_s
        self._check_links(now_s)
        p = state.p_pos[0].numpy()
        e = state.e_pos[0].numpy()
        self.result.trajectory.append((t, p.copy(), e.copy()))
        cap = self.sc.capture
        # The world's own rules (sitl_mock.world.judge), applied to telemetry.
        playing = torch.from_numpy(self.ctl.e_active.copy()).unsqueeze(0)
        captured, escaped = judge(self.sc, state.p_pos, state.p_active, state.e_pos, playing)
        for j, sysid in enumerate(self.b.target_ids):
            if bool(captured[0, j]):
                self.ctl.e_active[j] = False
                self.captured_at[sysid] = t
                self.event("captured", sysid, f"evader {sysid} captured at {t:.1f} s")
            elif bool(escaped[0, j]):
                self.event("escaped", sysid, f"evader {sysid} left the arena at {t:.1f} s")
                self.finish("escaped", f"evader {sysid} escaped")
                return
        if not self.ctl.e_active.any():
            self.finish("captured", "every evader captured")
        elif t >= self.sc.timing.max_time_s:
            self.finish("timeout", f"max_time_s {self.sc.timing.max_time_s:.0f} reached")
        elif len(self.team) < cap.count:
            self.finish(
                "aborted",
                f"{len(self.team)} pursuer(s) left in the team; the capture rule needs {cap.count}",
            )

    def _check_links(self, now_s: float) -> None:
        fresh = self.tel.fresh(0, now_s)
        for sysid in list(self.team):
            v = self.reg.vehicles[sysid]
            i = self.p_index[sysid]
            hb_age = now_s - v.t_heartbeat_s
            # Positions decide: a late heartbeat alone (1 Hz, easily delayed) is no reason
            # to drop a pursuer whose telemetry is flowing; a dead link stops both.
            stale = not fresh[i]
            if stale and sysid not in self._stale_reported and sysid not in self._rejoining:
                # Out of the team, but still streamed (level, hover thrust) for a while: a
                # short gap must not trip the vehicle's own setpoint-loss failsafe.
                self._stale_reported[sysid] = now_s
                self.ctl.team_mask[i] = False
                self.event(
                    "stale",
                    sysid,
                    f"no telemetry for {self.tel.position_age_s(sysid, now_s):.1f} s"
                    f" (heartbeat {hb_age:.1f} s): out of the team",
                )
            elif (
                stale
                and sysid in self.ctl.streaming
                and now_s - self._stale_reported.get(sysid, now_s) > self.cfg.heartbeat_timeout_s
            ):
                # Lost: no more setpoints. A vehicle whose position we do not know is
                # better off in its own failsafe (PX4 holds position after COM_OF_LOSS_T)
                # than coasting on blind attitude setpoints.
                self.ctl.streaming.discard(sysid)
                self.event(
                    "lost",
                    sysid,
                    f"no usable telemetry for {self.cfg.heartbeat_timeout_s:.0f} s: no more "
                    "setpoints (its own failsafe holds it); rejoins if its link comes back",
                )
            elif (
                not stale
                and sysid in self._stale_reported
                and v.t_heartbeat_s > self._stale_reported[sysid]
            ):
                # Back: positions again and a heartbeat since it went stale (so the mode
                # we know is its mode now, not the one from before the gap).
                del self._stale_reported[sysid]
                self._start_rejoin(v)
        # A stale vehicle stays counted in the team until it is released; the capture rule
        # only counts fresh ones (TeamState.p_active).
        n_fresh = len(self.team - set(self._stale_reported) - self._rejoining)
        if n_fresh >= self.sc.capture.count:
            self._undermanned_since = None
            return
        # Telemetry gaps come and go (a radio fade, a stalled host): give up only when too
        # few pursuers have had live telemetry for a whole heartbeat timeout.
        if self._undermanned_since is None:
            self._undermanned_since = now_s
        elif (
            now_s - self._undermanned_since > self.cfg.heartbeat_timeout_s and self.outcome is None
        ):
            self.finish(
                "aborted",
                f"only {n_fresh} pursuer(s) with live telemetry; the capture "
                f"rule needs {self.sc.capture.count}",
            )

    def _start_rejoin(self, v: Vehicle) -> None:
        self._rejoining.add(v.sysid)
        self._side_tasks.append(asyncio.get_running_loop().create_task(self._rejoin(v)))

    async def _rejoin(self, v: Vehicle) -> None:
        """A lost pursuer whose link is back: into OFFBOARD again if its failsafe took it
        to hold, then back in the team; a pilot's mode (anything else) releases it."""
        assert v.autopilot is not None  # only pursuers with a profile are in the team
        i = self.p_index[v.sysid]
        try:
            if self.outcome is not None or v.released:
                return
            if not v.autopilot.is_offboard(v.custom_mode):
                if not v.autopilot.is_hold(v.custom_mode):
                    self.release(v, f"back in {v.mode_name} (not its failsafe): released")
                    return
                self.ctl.streaming.add(v.sysid)  # level setpoints first, as PX4 wants
                await self.b.clock.sleep(self.cfg.stream_before_s)
                if self.outcome is not None or v.released:
                    return  # ended meanwhile: hold_all holds it, never switch it back in
                try:
                    await set_mode(
                        self.reg, v, v.autopilot.offboard_mode(), policy=self.cfg.commands
                    )
                except CommandError as exc:
                    self.ctl.streaming.discard(v.sysid)
                    self.release(v, f"link back but cannot re-enter offboard: {exc}")
                    return
                if self.outcome is not None:
                    return
            self.ctl.streaming.add(v.sysid)
            self.ctl.team_mask[i] = True
            self._back_at[v.sysid] = self.b.clock.now()
            self.event("rejoined", v.sysid, f"telemetry back, in {v.mode_name}: rejoins the team")
        finally:
            self._rejoining.discard(v.sysid)

    async def _hold(self, v: Vehicle) -> None:
        assert v.autopilot is not None  # only pursuers with a profile are commanded
        try:
            await set_mode(self.reg, v, v.autopilot.hold_mode(), policy=self.cfg.commands)
            self.result.held.append(v.sysid)
            self.event("hold", v.sysid, f"in {v.autopilot.hold_mode().name}")
        except CommandError as exc:
            self.event("hold-failed", v.sysid, str(exc))

    async def hold_all(self) -> None:
        self.ctl.engaged = False  # level hover setpoints while the hold switch goes through
        targets = [
            self.reg.vehicles[s]
            for s in sorted(self.commanded)
            if not self.reg.vehicles[s].released
        ]

        async def one(v: Vehicle) -> None:
            try:
                await self._hold(v)
            finally:
                self.ctl.streaming.discard(v.sysid)

        await asyncio.gather(*(one(v) for v in targets), *self._side_tasks)
        self.ctl.streaming.clear()

    async def run(self) -> EngagementResult:
        self.reg.mode_listeners.append(self.on_mode)
        self.ctl.listeners.append(self.on_tick)
        for link in self.b.links:
            link.listeners.append(self.on_link)
        self.ctl.on_event = lambda kind, text: self.event(kind, None, text)
        task = asyncio.current_task()
        try:
            await self.discover()
            await self.airborne()
            await self.hover_thrusts()
            await self.switch_in()
            self.ctl.engage()
            await self.done.wait()
        except asyncio.CancelledError:
            if task is not None:
                task.uncancel()  # Ctrl-C: still hold every pursuer before leaving
            self.finish("aborted", "interrupted (Ctrl-C)")
        except SwarmctlError as exc:
            self.event("error", getattr(exc, "sysid", None), str(exc))
            self.finish("aborted", str(exc))
        finally:
            duration = self.ctl.t_engagement_s if self.ctl.engaged else 0.0
            await self.hold_all()
            self.reg.mode_listeners.remove(self.on_mode)
            self.ctl.listeners.remove(self.on_tick)
            for link in self.b.links:
                link.listeners.remove(self.on_link)
            self.ctl.on_event = None
        r = self.result
        r.outcome = self.outcome or "aborted"
        r.duration_s = duration
        r.evaders = [
            {"id": s, "captured_at_s": None if t is None else round(t, 3)}
            for s, t in self.captured_at.items()
        ]
        r.loop = self.ctl.stats.summary()
        r.policy = self.ctl.policy.name
        r.links = self.b.link_stats()
        r.registry = self.reg.stats.as_dict()
        r.telemetry = self.tel.stats.as_dict()
        if self.reg.adsb is not None:
            r.telemetry["adsb"] = self.reg.adsb.stats.as_dict()
        return r


async def run_engagement(
    bridge: Bridge,
    config: EngagementConfig | None = None,
    *,
    on_event: Callable[[Event], None] | None = None,
) -> EngagementResult:
    """Fly one engagement over an open ``bridge``; never raises for vehicle problems:
    they end it as ``aborted`` with the reason (after holding every pursuer it commanded)."""
    return await _Engagement(bridge, config or EngagementConfig(), on_event).run()
