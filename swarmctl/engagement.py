"""One engagement, start to end, over a :class:`~swarmctl.bridge.Bridge`.

Discover every vehicle (a timeout names the missing system ids), wait for position
estimates and for the pursuers to be airborne (or, with ``takeoff``, fly grounded ones
up to their deployment: see :meth:`_Engagement.take_off`), read each pursuer's hover
thrust, prepare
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

from swarmcore.frames import enu_to_geodetic
from swarmcore.world import BatchedWorld, TeamState, judge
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
    disarm,
    read_param,
    send_command,
    send_position_target,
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
MAV_LANDED_STATE_ON_GROUND = 1
POSITION_SETPOINT_HZ = 10.0  # simulated; PX4 leaves OFFBOARD below about 2 Hz


@dataclass(frozen=True)
class EngagementConfig:
    discover_timeout_s: float = 15.0
    position_timeout_s: float = 10.0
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
        self.taking_off: set[int] = set()  # grounded pursuers the take-off flies
        self._position_targets: dict[int, tuple[float, float, float]] = {}  # sysid -> lat/lon/alt
        self._position_task: asyncio.Task[None] | None = None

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
        now = self.b.clock.now
        await self.wait_for(
            lambda: [s for s in self.reg.tracked_ids() if not self.tel.fresh_one(s, now())],
            self.cfg.position_timeout_s,
            "usable position (GLOBAL_POSITION_INT)",
        )

    def _airborne(self, v: Vehicle) -> bool:
        """Armed and flying: EXTENDED_SYS_STATE's landed state when the vehicle reports
        one, else at least AIRBORNE_MIN_UP_M above the origin."""
        return v.armed and not self._landed(v)

    def _landed(self, v: Vehicle) -> bool:
        if v.landed_state:
            return v.landed_state == MAV_LANDED_STATE_ON_GROUND
        return bool(self.tel.pos_enu_m[0][self.p_index[v.sysid]][2] <= AIRBORNE_MIN_UP_M)

    def _not_airborne(self) -> list[int]:
        return [v.sysid for v in self.reg.pursuers() if not self._airborne(v)]

    async def airborne(self) -> None:
        grounded = self._not_airborne()
        if not grounded:
            return
        if self.cfg.takeoff:
            await self.take_off(grounded)
            return
        timeout = self.cfg.airborne_timeout_s
        self.event(
            "waiting",
            None,
            f"pursuer(s) {grounded} on the ground (or disarmed): waiting up to {timeout:.0f} s "
            "for them to be airborne (--takeoff flies them up)",
        )
        try:
            await self.wait_for(self._not_airborne, timeout, "airborne state")
        except DiscoveryTimeout as exc:
            raise EngagementError(
                f"pursuer(s) {exc.missing} still on the ground (or disarmed) after "
                f"{timeout:.0f} s: take them off first, or use --takeoff"
            ) from None

    # ------------------------------------------------------------------ take-off
    def deployment_enu_m(self) -> np.ndarray:
        """``(Np, 3)``: where the scenario deploys each pursuer for ``deployment_seed``
        (the first draw of ``BatchedWorld(scenario, 1, seed)``, as the mock draws it)."""
        world = BatchedWorld(self.sc, 1, seed=self.cfg.deployment_seed)
        return world.p_pos[0].double().numpy()

    def _distance_m(self, sysid: int, target: np.ndarray) -> float:
        pos = self.tel.pos_enu_m[0][self.p_index[sysid]]
        return float(np.linalg.norm(pos - target))

    async def _stream_positions(self) -> None:
        """SET_POSITION_TARGET_GLOBAL_INT to every pursuer in ``_position_targets``."""
        clock = self.b.clock
        t0 = clock.now()
        period = 1.0 / POSITION_SETPOINT_HZ
        k = 0
        while True:
            boot_ms = round((clock.now() - t0) * 1000.0)
            for sysid, (lat, lon, alt) in list(self._position_targets.items()):
                send_position_target(self.reg.vehicles[sysid], lat, lon, alt, boot_ms)
            k += 1
            await clock.sleep_until(t0 + k * period)

    def _stop_positions(self) -> None:
        self._position_targets.clear()
        task, self._position_task = self._position_task, None
        if task is not None:
            task.cancel()

    async def _set_mode_retrying(self, v: Vehicle, mode: Any) -> None:
        """``set_mode``, retried after TEMPORARILY_REJECTED (PX4: no fresh setpoints yet)."""
        for retry in range(self.cfg.mode_retries + 1):
            try:
                await set_mode(self.reg, v, mode, policy=self.cfg.commands)
                return
            except CommandRejected as exc:
                if exc.result != MAV_RESULT_TEMPORARILY_REJECTED or retry == self.cfg.mode_retries:
                    raise
                await self.b.clock.sleep(max(self.cfg.stream_before_s, 0.5))

    async def take_off(self, grounded: list[int]) -> None:
        """``--takeoff``: fly each grounded pursuer up to its deployment point, then hold.

        Per pursuer: the mode a take-off needs (Copter: GUIDED), arm, MAV_CMD_NAV_TAKEOFF
        to its deployment altitude (PX4: AMSL; Copter: above home, taken as the scenario
        origin's altitude), wait for the climb; then position setpoints to its deployment
        point in OFFBOARD / GUIDED until every pursuer is within ``deploy_tolerance_m``
        (one ``takeoff_timeout_s`` for it all: a timeout names the laggards), then the
        hold mode, from which the engagement switches in as it does for airborne ones.
        Any failure ends the engagement (the caller holds what flies, disarms what we
        armed that is still on the ground).
        """
        if not self.cfg.allow_arm:
            raise EngagementError(
                f"--takeoff would arm and fly pursuer(s) {grounded}: these are not the "
                "embedded mock's vehicles; add --live"
            )
        targets = self.deployment_enu_m()
        origin = self.sc.origin
        tol = self.cfg.deploy_tolerance_m
        clock = self.b.clock
        deadline = clock.now() + self.cfg.takeoff_timeout_s
        self.event(
            "takeoff",
            None,
            f"pursuers {grounded}: take-off and flight to the deployment of seed "
            f"{self.cfg.deployment_seed} (within {tol:.0f} m)",
        )

        async def until(pred: Callable[[], bool]) -> bool:
            while not pred():
                if clock.now() >= deadline:
                    return False
                await clock.sleep(0.1, min_wall_s=0.01)
            return True

        async def one(sysid: int) -> None:
            v = self.reg.vehicles[sysid]
            ap = v.autopilot
            assert ap is not None  # checked in discover()
            i = self.p_index[sysid]
            e, n, u = (float(x) for x in targets[i])
            self.commanded.add(sysid)
            try:
                first = ap.takeoff_first_mode()
                if first is not None and v.custom_mode != first.custom_mode:
                    await set_mode(self.reg, v, first, policy=self.cfg.commands)
                if not v.armed:
                    await arm(self.reg, v, policy=self.cfg.commands)
                    self.event("armed", sysid, f"armed on the ground in {v.mode_name}")
                here = self.tel.pos_enu_m[0][i]
                # A deployment on the floor still climbs: a take-off must go up.
                climb_to = max(u, float(here[2]) + AIRBORNE_MIN_UP_M)
                _, _, amsl = enu_to_geodetic(float(here[0]), float(here[1]), climb_to, origin)
                await send_command(
                    self.reg,
                    v,
                    MAV_CMD_NAV_TAKEOFF,
                    ap.takeoff_params(amsl, climb_to),
                    policy=self.cfg.commands,
                )
            except CommandError as exc:
                raise EngagementError(f"pursuer {sysid}: take-off refused: {exc}") from None
            self.event("takeoff", sysid, f"climbing to {climb_to:.0f} m")
            if not await until(lambda: self.tel.pos_enu_m[0][i][2] >= climb_to - tol):
                return  # the deployment wait below names it
            self.event("climbed", sysid, f"at {self.tel.pos_enu_m[0][i][2]:.0f} m")
            self._position_targets[sysid] = enu_to_geodetic(e, n, u, origin)
            if self._position_task is None:
                self._position_task = asyncio.create_task(self._stream_positions())
            await clock.sleep(self.cfg.stream_before_s)  # a live stream before OFFBOARD
            try:
                await self._set_mode_retrying(v, ap.offboard_mode())
            except CommandError as exc:
                raise EngagementError(
                    f"pursuer {sysid}: cannot enter {ap.offboard_mode().name} to fly to its "
                    f"deployment: {exc}"
                ) from None
            deploying.add(sysid)
            self.event("deploying", sysid, f"to {e:.0f}, {n:.0f}, {u:.0f} m ENU")

        def lagging() -> list[int]:
            return [
                s
                for s in grounded
                if s not in self._position_targets
                or self._distance_m(s, targets[self.p_index[s]]) > tol
                or not self.reg.vehicles[s].autopilot.is_offboard(  # type: ignore[union-attr]
                    self.reg.vehicles[s].custom_mode
                )
            ]

        def left_offboard() -> list[int]:
            return [
                s
                for s in sorted(deploying)
                if not self.reg.vehicles[s].autopilot.is_offboard(  # type: ignore[union-attr]
                    self.reg.vehicles[s].custom_mode
                )
            ]

        deploying: set[int] = set()  # in OFFBOARD / GUIDED, flying to their point
        self.taking_off.update(grounded)
        tasks = [asyncio.create_task(one(s)) for s in grounded]
        try:
            # The first failure ends the take-off of all (no vehicle goes on climbing).
            await asyncio.wait(tasks, return_when=asyncio.FIRST_EXCEPTION)
            for t in tasks:
                if t.done() and t.exception() is not None:
                    raise t.exception()  # type: ignore[misc]
            if not await until(lambda: not lagging() or bool(left_offboard())):
                late = lagging()
                far = ", ".join(
                    f"{s}: {self._distance_m(s, targets[self.p_index[s]]):.0f} m" for s in late
                )
                raise EngagementError(
                    f"pursuer(s) {late} not within {tol:.0f} m of their deployment after "
                    f"{self.cfg.takeoff_timeout_s:.0f} s ({far})"
                )
            gone = left_offboard()
            if gone:
                # A pilot or the vehicle's own failsafe (PX4: setpoints lost) took it: the
                # bridge never switches it back by itself.
                modes = ", ".join(f"{s}: {self.reg.vehicles[s].mode_name}" for s in gone)
                raise EngagementError(
                    f"pursuer(s) {gone} left OFFBOARD/GUIDED while flying to their "
                    f"deployment ({modes}): pilot or failsafe"
                )
            for sysid in grounded:
                v = self.reg.vehicles[sysid]
                assert v.autopilot is not None
                try:
                    await set_mode(self.reg, v, v.autopilot.hold_mode(), policy=self.cfg.commands)
                except CommandError as exc:
                    raise EngagementError(
                        f"pursuer {sysid}: cannot hold at its deployment: {exc}"
                    ) from None
                d = self._distance_m(sysid, targets[self.p_index[sysid]])
                self.event("deployed", sysid, f"{d:.1f} m from its deployment point, holding")
        finally:
            for t in tasks:
                t.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)
            self._stop_positions()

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
                await self._set_mode_retrying(v, v.autopilot.offboard_mode())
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
        # The world's own rules (swarmcore.world.judge), applied to telemetry.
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

    async def _disarm(self, v: Vehicle) -> bool:
        try:
            await disarm(self.reg, v, policy=self.cfg.commands)
        except CommandError as exc:
            self.event("disarm-failed", v.sysid, str(exc))
            return False
        self.event("disarmed", v.sysid, "still on the ground after a failed take-off")
        return True

    async def hold_all(self) -> None:
        self.ctl.engaged = False  # level hover setpoints while the hold switch goes through
        self._stop_positions()
        targets = [
            self.reg.vehicles[s]
            for s in sorted(self.commanded)
            if not self.reg.vehicles[s].released
        ]

        async def one(v: Vehicle) -> None:
            try:
                vz = float(self.tel.vel_enu_m_s[0][self.p_index[v.sysid]][2])
                if v.sysid in self.taking_off and self._landed(v) and abs(vz) < 0.5:
                    if not v.armed:
                        self.event("grounded", v.sysid, "on the ground, disarmed")
                    elif not await self._disarm(v):  # armed by the take-off, still down
                        await self._hold(v)  # refused (it had just lifted off): hold it
                else:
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
