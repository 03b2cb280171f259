"""The lifecycle of one engagement over a :class:`~swarmctl.bridge.Bridge`.

Discover every vehicle (a timeout names the missing system ids), wait for position
estimates and for the pursuers to be airborne (or, with ``takeoff``, fly grounded ones
up to their deployment: :mod:`swarmctl.engagement.takeoff`), read each pursuer's hover
thrust, prepare ArduPilot (GUID_OPTIONS bit 3, verified, or refuse), stream setpoints,
switch to OFFBOARD / GUIDED (arming only when allowed), confirm every mode in the
heartbeat, engage, judge captures and escapes from telemetry with the scenario's rules,
and at the end (or on Ctrl-C, or on any failure after the first mode change) command
every pursuer the bridge still controls to hold and confirm it.

A pursuer that leaves OFFBOARD/GUIDED by itself during the engagement (a pilot took
over, a failsafe) is released: no more setpoints, out of the team, an event, and the
bridge never switches it back. A stale pursuer leaves the team until it is fresh again
(:mod:`swarmctl.engagement.health`).
"""

from __future__ import annotations

import asyncio
import gc
import logging
from collections.abc import Callable
from typing import Any

import torch

from swarmcore.world import TeamState, judge
from swarmctl.autopilots import ArduPilotCopter
from swarmctl.autopilots.ardupilot import GUID_OPTIONS_THRUST_AS_THRUST
from swarmctl.bridge import Bridge
from swarmctl.engagement.health import LinkHealth
from swarmctl.engagement.result import EngagementConfig, EngagementResult, Event, Outcome
from swarmctl.engagement.startup import Startup
from swarmctl.engagement.takeoff import TakeOff
from swarmctl.errors import (
    CommandError,
    CommandRejected,
    DiscoveryTimeout,
    EngagementError,
    SwarmctlError,
)
from swarmctl.link import LinkEvent
from swarmctl.protocol import (
    MAV_PARAM_TYPE_INT32,
    MAV_RESULT_TEMPORARILY_REJECTED,
    arm,
    disarm,
    read_param,
    set_mode,
    set_param,
)
from swarmctl.registry import Vehicle
from swarmctl.vehicle_clock import VehicleClock

__all__ = ["Engagement", "run_engagement"]

log = logging.getLogger(__name__)


class Engagement:
    #: True: what is alive when the pursuers are switched in (modules, torch, the policy,
    #: the take-off's state) moves to gc's permanent generation until the engagement
    #: ends (``gc.freeze``, then ``gc.unfreeze``), so the loop's full collections do not
    #: traverse it inside a tick (issue 11); False: the benches' same-run baseline
    freeze_gc: bool = True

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
        self.done = asyncio.Event()
        self.outcome: Outcome | None = None
        self.takeoff = TakeOff(self)
        self.health = LinkHealth(self)
        self.startup = Startup(self)
        self.t_start_s = bridge.clock.now()

    @property
    def team(self) -> set[int]:
        """Pursuers counted in the team (the controller's membership)."""
        return self.ctl.members.team

    # ------------------------------------------------------------------ events
    def event(self, kind: str, sysid: int | None, text: str) -> None:
        ev = Event(
            self.ctl.t_engagement_s, kind, sysid, text, t_run_s=self.b.clock.now() - self.t_start_s
        )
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
            await clock.sleep(0.1, min_wall_s=0.01)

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
        await self.startup.wait_ready()

    async def set_mode_retrying(self, v: Vehicle, mode: Any) -> None:
        """``set_mode``, retried after TEMPORARILY_REJECTED (PX4: no fresh setpoints yet)."""
        for retry in range(self.cfg.mode_retries + 1):
            try:
                await set_mode(self.reg, v, mode, policy=self.cfg.commands)
                return
            except CommandRejected as exc:
                if exc.result != MAV_RESULT_TEMPORARILY_REJECTED or retry == self.cfg.mode_retries:
                    raise
                await self.b.clock.sleep(max(self.cfg.stream_before_s, 0.5))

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
        self.ctl.start_streaming(*(v.sysid for v in pursuers))
        await self.b.clock.sleep(self.cfg.stream_before_s)

        async def one(v: Vehicle) -> int | None:
            assert v.autopilot is not None
            self.commanded.add(v.sysid)
            try:
                await self.set_mode_retrying(v, v.autopilot.offboard_mode())
                if not v.armed:
                    await arm(self.reg, v, policy=self.cfg.commands)
            except CommandError as exc:
                self.event("mode-failed", v.sysid, str(exc))
                self.ctl.stop_streaming(v.sysid)
                return None
            return v.sysid

        ok = [s for s in await asyncio.gather(*(one(v) for v in pursuers)) if s is not None]
        if len(ok) < self.sc.capture.count:
            raise EngagementError(
                f"only {len(ok)} pursuer(s) entered {pursuers[0].autopilot.offboard_mode().name}"  # type: ignore[union-attr]
                f"; the capture rule needs {self.sc.capture.count}"
            )
        for s in ok:
            self.ctl.include(s)
        self.event("engaged", None, f"pursuers {sorted(ok)} under {self.ctl.policy.name}")

    # ------------------------------------------------------------------ flight
    def on_mode(self, v: Vehicle, old: int, new: int) -> None:
        if v.role != "pursuer" or v.sysid not in self.team or v.autopilot is None:
            return
        if self.ctl.engaged and not v.autopilot.is_offboard(new) and self.outcome is None:
            if self.health.on_mode(v, old, new):
                return
            self.release(
                v,
                f"left {v.autopilot.mode_name(old)} for {v.autopilot.mode_name(new)}"
                " (pilot or failsafe): released",
            )

    def release(self, v: Vehicle, why: str) -> None:
        v.released = True
        self.ctl.release(v.sysid, why)
        self.result.released.append(v.sysid)
        self.event("released", v.sysid, why)

    def on_tick(self, state: TeamState, act: torch.Tensor, now_s: float) -> None:
        if not self.ctl.engaged or self.outcome is not None:
            return
        t = self.ctl.t_engagement_s
        p = state.p_pos[0].numpy()
        e = state.e_pos[0].numpy()
        self.result.trajectory.append((t, p.copy(), e.copy()))
        cap = self.sc.capture
        # The world's own rules (swarmcore.world.judge), applied to telemetry.
        playing = torch.from_numpy(self.ctl.e_active.copy()).unsqueeze(0)
        captured, escaped = judge(self.sc, state.p_pos, state.p_active, state.e_pos, playing)
        for j, sysid in enumerate(self.b.target_ids):
            if bool(captured[0, j]):
                self.ctl.capture(j)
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

    async def _hold(self, v: Vehicle) -> None:
        assert v.autopilot is not None  # only pursuers with a profile are commanded
        try:
            await set_mode(self.reg, v, v.autopilot.hold_mode(), policy=self.cfg.commands)
            self.result.held.append(v.sysid)
            self.event("hold", v.sysid, f"in {v.autopilot.hold_mode().name}")
        except CommandError as exc:
            self.event("hold-failed", v.sysid, str(exc))

    async def _disarm(self, v: Vehicle) -> bool:
        try:
            await disarm(self.reg, v, policy=self.cfg.commands)
        except CommandError as exc:
            self.event("disarm-failed", v.sysid, str(exc))
            return False
        self.event("disarmed", v.sysid, "still on the ground after a failed take-off")
        return True

    async def hold_all(self) -> None:
        self.ctl.disengage()  # level hover setpoints while the hold switch goes through
        self.takeoff.stop_positions()
        targets = [
            self.reg.vehicles[s]
            for s in sorted(self.commanded)
            if not self.reg.vehicles[s].released
        ]

        async def one(v: Vehicle) -> None:
            try:
                vz = float(self.tel.vel_enu_m_s[0][self.p_index[v.sysid]][2])
                if v.sysid in self.takeoff.taking_off and self.takeoff.landed(v) and abs(vz) < 0.5:
                    if not v.armed:
                        self.event("grounded", v.sysid, "on the ground, disarmed")
                    elif not await self._disarm(v):  # armed by the take-off, still down
                        await self._hold(v)  # refused (it had just lifted off): hold it
                else:
                    await self._hold(v)
            finally:
                self.ctl.stop_streaming(v.sysid)

        await asyncio.gather(*(one(v) for v in targets), *self.health.tasks)
        self.ctl.stop_streaming()

    async def run(self) -> EngagementResult:
        self.reg.mode_listeners.append(self.on_mode)
        self.ctl.listeners.append(self.on_tick)
        self.ctl.checks.append(self.health.check)
        for link in self.b.links:
            link.listeners.append(self.on_link)
        self.ctl.on_event = lambda kind, text: self.event(kind, None, text)
        task = asyncio.current_task()
        frozen = False
        try:
            await self.discover()
            await self.takeoff.airborne()
            await self.startup.read_parameters()
            await self.switch_in()
            if self.freeze_gc:
                gc.freeze()  # cheap (a list splice); unfrozen below, garbage and all
                frozen = True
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
            self.ctl.checks.remove(self.health.check)
            for link in self.b.links:
                link.listeners.remove(self.on_link)
            self.ctl.on_event = None
            if frozen:
                gc.unfreeze()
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
        self.b.streams.measure()
        r.streams = self.b.streams.summary()
        if isinstance(self.b.clock, VehicleClock):
            r.clock = self.b.clock.summary()
        r.registry = self.reg.stats.as_dict()
        telemetry: dict[str, Any] = dict(self.tel.stats.as_dict())
        if self.reg.adsb is not None:
            telemetry["adsb"] = self.reg.adsb.stats.as_dict()
        r.telemetry = telemetry
        return r


async def run_engagement(
    bridge: Bridge,
    config: EngagementConfig | None = None,
    *,
    on_event: Callable[[Event], None] | None = None,
) -> EngagementResult:
    """Fly one engagement over an open ``bridge``; never raises for vehicle problems:
    they end it as ``aborted`` with the reason (after holding every pursuer it commanded)."""
    return await Engagement(bridge, config or EngagementConfig(), on_event).run()
