"""The fixed-rate control loop: snapshot, policy, clamp, SET_ATTITUDE_TARGET, send.

Deadlines are absolute (``t0 + k * period`` on the injected clock, the one the embedded
mock shares under ``--speedup``), so the loop does not drift; a tick that wakes more than
one period late counts the deadlines it missed and rejoins the schedule instead of
bursting. The rate defaults to the scenario's ``timing.dt_s``: the rate the policy was
trained at.

Each tick builds the policy's :class:`~swarmcore.world.TeamState` from telemetry, runs
``policy.act`` under ``torch.inference_mode``, clamps to the pursuer's action bounds and
encodes one SET_ATTITUDE_TARGET per streaming pursuer (``attitude_targets``): the
quaternion NED <- FRD with body z along the commanded thrust direction about a **held
heading**, and the collective thrust in the autopilot's own units, body rates ignored by
the type mask. A policy that raises or returns non-finite actions is replaced for that
tick by the rule-based pursuer.

(Why the heading is held and how the thrust maps: :mod:`swarmctl.controller_attitude`.)

``swap_policy`` takes effect at the next tick boundary (the REST hot-swap builds on it).

Who flies is the controller's :class:`~swarmctl.membership.Membership`, changed only
through its methods (``include``, ``exclude``, ``release``, ``start_streaming``,
``stop_streaming``, ``capture``, ``engage``, ``disengage``); ``team_mask``, ``e_active``
and ``streaming`` are read-only views of it. The ``checks`` (the engagement's link
health) run at the start of each tick, before its state is built, so a membership change
they make flies on that very tick, not the next one.
"""

from __future__ import annotations

import asyncio
import logging
import math
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from policy.base import Policy
from policy.drag_comp import DragCompensator, compensates_drag
from policy.heuristic import HeuristicPursuer
from swarmcore.clock import Clock
from swarmcore.scenario import Scenario
from swarmcore.world import TeamState, limits_of
from swarmctl.controller_attitude import attitude_targets
from swarmctl.link import MavLink
from swarmctl.membership import Membership, Status
from swarmctl.registry import Registry, Vehicle
from swarmctl.safety import SafetyConfig, SafetyLayer
from swarmctl.team import act_on_active
from swarmctl.telemetry import TelemetryStore

__all__ = ["ATTITUDE_TYPE_MASK", "Controller", "ControllerStats", "TickCheck", "TickListener"]

log = logging.getLogger(__name__)

#: SET_ATTITUDE_TARGET type_mask: ignore the three body rates, use attitude and thrust.
ATTITUDE_TYPE_MASK = 0b0000_0111
#: A policy's action may exceed its bounds by float rounding, not more.
BOUND_TOLERANCE = 1e-3

#: ``listener(state, actions, t_s)`` after every tick's sends (capture judging, records).
TickListener = Callable[[TeamState, torch.Tensor, float], None]
#: ``check(t_s)`` at the start of every tick, before its state is built (link health).
TickCheck = Callable[[float], None]


def _pct(values: list[float], q: float) -> float:
    return float(np.percentile(values, q)) if values else math.nan


@dataclass
class ControllerStats:
    """Loop figures; latencies and jitter in wall-clock milliseconds, and the tick's
    CPU time (``time.thread_time``: what a loaded, shared host inflates least)."""

    rate_hz: float
    ticks: int = 0
    deadline_misses: int = 0
    policy_errors: int = 0  # ticks flown by the rule-based fallback instead
    policy_exceptions: int = 0
    policy_nonfinite: int = 0
    policy_out_of_bounds: int = 0
    overruns: int = 0  # ticks that ran past the next deadline (that one is skipped)
    setpoints_sent: int = 0
    drag_ff: bool = False  # the controller compensates the policy's thrust for drag
    safety: dict[str, Any] = field(default_factory=dict)
    latency_ms: deque[float] = field(default_factory=lambda: deque(maxlen=100_000))
    jitter_ms: deque[float] = field(default_factory=lambda: deque(maxlen=100_000))
    cpu_ms: deque[float] = field(default_factory=lambda: deque(maxlen=100_000))

    def summary(self) -> dict[str, Any]:
        lat = list(self.latency_ms)
        jit = list(self.jitter_ms)
        cpu = list(self.cpu_ms)
        return {
            "rate_hz": self.rate_hz,
            "ticks": self.ticks,
            "deadline_misses": self.deadline_misses,
            "latency_ms_p50": round(_pct(lat, 50), 3) if lat else None,
            "latency_ms_p99": round(_pct(lat, 99), 3) if lat else None,
            "jitter_ms_p99": round(_pct(jit, 99), 3) if jit else None,
            "cpu_ms_p50": round(_pct(cpu, 50), 3) if cpu else None,
            "cpu_ms_p99": round(_pct(cpu, 99), 3) if cpu else None,
            "policy_errors": self.policy_errors,
            "policy_exceptions": self.policy_exceptions,
            "policy_nonfinite": self.policy_nonfinite,
            "policy_out_of_bounds": self.policy_out_of_bounds,
            "overruns": self.overruns,
            "setpoints_sent": self.setpoints_sent,
            "drag_ff": self.drag_ff,
            "safety": dict(self.safety),
        }


class Controller:
    """Streams setpoints to the pursuers in ``streaming`` at a fixed rate."""

    def __init__(
        self,
        scenario: Scenario,
        policy: Policy,
        *,
        registry: Registry,
        telemetry: TelemetryStore,
        clock: Clock,
        rate_hz: float | None = None,
        safety: SafetyConfig | None = None,
        drag_ff: bool = False,
    ) -> None:
        """``drag_ff``: add the drag each pursuer meets, fitted online from its telemetry,
        to the policy's thrust (:mod:`policy.drag_comp`); not to a policy that cancels
        drag itself (the rule-based pursuer, the fallback included; the scripted lead
        pursuit, ``intercept``, has no feed-forward and is compensated)."""
        self.scenario = scenario
        self.policy = policy
        self._pending: Policy | None = None
        self.fallback = HeuristicPursuer(scenario)
        self.registry = registry
        self.telemetry = telemetry
        self.clock = clock
        self.rate_hz = float(rate_hz) if rate_hz else 1.0 / scenario.timing.dt_s
        if not (0 < self.rate_hz <= 1000):
            raise ValueError(f"control rate must be in (0, 1000] Hz, got {self.rate_hz}")
        self.period_s = 1.0 / self.rate_hz
        limits = limits_of(scenario.pursuer)
        self.bounds = limits.bounds
        self.drag_ff = DragCompensator(limits) if drag_ff else None
        self._low = np.array(self.bounds.low())
        self._high = np.array(self.bounds.high())
        self._low_tol = self._low - BOUND_TOLERANCE
        self._high_tol = self._high + BOUND_TOLERANCE
        self.stats = ControllerStats(rate_hz=self.rate_hz, drag_ff=drag_ff)
        #: geofence and separation between policy and link (replaceable: tests, config)
        self.safety = SafetyLayer(scenario, self.bounds, safety)
        self.stats.safety = self.safety.stats.as_dict()  # its settings before the first tick
        #: ``on_event(kind, text)``: fallback ticks and such (the engagement's event log)
        self.on_event: Callable[[str, str], None] | None = None
        n_p, n_e = len(telemetry.pursuer_ids), len(telemetry.target_ids)
        #: who flies, who is streamed, which targets play: changed by the methods below
        self.members = Membership(telemetry.pursuer_ids, n_e)
        #: False: level hover setpoints (before the engagement starts); True: the policy
        self._engaged = False
        self.t_engage_s: float | None = None
        self.checks: list[TickCheck] = []
        self.listeners: list[TickListener] = []
        self._stop = asyncio.Event()
        self._hover_default = scenario.pursuer.hover_thrust
        self._hover = np.full(n_p, self._hover_default)
        self._min_elev_default = float(self.bounds.low()[0])
        self._min_elev_rad = np.full(n_p, self._min_elev_default)
        #: the heading each streaming pursuer holds (ENU rad; NaN: its current one)
        self._heading_rad = np.full(n_p, np.nan)
        #: ArduPilot's ATC_ANGLE_BOOST: the autopilot divides the thrust by cos(tilt)
        self._angle_boost = np.zeros(n_p, dtype=bool)
        #: "hold" (the heading held, see the module doc) or "thrust" (yaw = a_psi, the old
        #: mapping, kept for bench_attitude's comparison)
        self.heading_mode = "hold"
        #: True: SET_ATTITUDE_TARGET packed by the link's AttitudeTargetEncoder (the same
        #: bytes, swarmctl.fast_encode); False: through pymavlink's message objects (the
        #: benches' same-run baseline)
        self.fast_encode = True

    # ------------------------------------------------------------------ control
    def swap_policy(self, policy: Policy) -> None:
        """Fly ``policy`` from the next tick on."""
        self._pending = policy

    def set_hover_thrust(self, sysid: int, hover_thrust: float) -> None:
        self._hover[self.telemetry.pursuer_ids.index(sysid)] = hover_thrust

    def set_angle_boost(self, sysid: int, enabled: bool) -> None:
        """Whether ``sysid`` boosts its thrust by 1/cos(tilt) itself (ArduPilot's
        ATC_ANGLE_BOOST): the bridge then sends the thrust times that cosine."""
        self._angle_boost[self.telemetry.pursuer_ids.index(sysid)] = enabled

    def held_heading_deg(self, sysid: int) -> float | None:
        """The heading ``sysid`` holds while streamed (ENU degrees; None: not streamed)."""
        h = self._heading_rad[self.telemetry.pursuer_ids.index(sysid)]
        return None if math.isnan(h) else math.degrees(h)

    def set_tilt_limit(self, sysid: int, tilt_max_deg: float) -> None:
        """The vehicle's own tilt limit: its commanded tilt is clipped to the smaller of
        that and the scenario's (the thrust elevation to at least 90 deg minus it), with
        the vertical thrust kept (:meth:`_clip_tilt`)."""
        i = self.telemetry.pursuer_ids.index(sysid)
        elev_rad = math.pi / 2 - math.radians(tilt_max_deg)
        self._min_elev_rad[i] = max(self._min_elev_default, elev_rad)

    def _clip_tilt(self, act: np.ndarray) -> None:
        """Clip each action's tilt to its vehicle's limit, in place, vertical thrust first.

        The thrust elevation rises to at least ``_min_elev_rad`` and the load factor
        falls by ``sin(elevation) / sin(clipped)``, so the vertical thrust is the one the
        policy asked for and only the horizontal thrust is given up, as PX4's and
        ArduPilot's position controllers limit a tilt (altitude has priority). The same
        load factor at the steeper elevation would climb: a 50 degree demand clipped to
        ArduCopter's stock 30 degrees has 1.35 times the vertical thrust, and stock SITL
        pursuers climbed to the arena's ceiling with it.
        """
        elev = act[:, 0]
        clipped = np.maximum(elev, self._min_elev_rad)
        ratio = np.sin(elev) / np.sin(clipped)
        act[:, 2] *= np.where(clipped > elev, np.minimum(np.maximum(ratio, 0.0), 1.0), 1.0)
        act[:, 0] = clipped

    def tilt_limit_deg(self, sysid: int) -> float:
        """The tilt the controller commands ``sysid`` at most, degrees."""
        i = self.telemetry.pursuer_ids.index(sysid)
        return math.degrees(math.pi / 2 - float(self._min_elev_rad[i]))

    @torch.inference_mode()  # as the tick runs
    def warm_up(self) -> None:
        """Run the policy and the encoder once on a dummy state: the first call of a torch
        op is slow, and the first engaged tick must not be."""
        state = self.telemetry.team_state(
            np.ones(len(self.telemetry.pursuer_ids), dtype=bool), self.e_active, 0.0
        )
        n_p = len(self.telemetry.pursuer_ids)
        attitude_targets(self._actions(state)[0], self._hover, np.zeros(n_p), self._angle_boost)
        st = self.stats
        st.policy_errors = st.policy_exceptions = st.policy_nonfinite = 0
        st.policy_out_of_bounds = 0

    # ------------------------------------------------------------------ membership
    @property
    def engaged(self) -> bool:
        return self._engaged

    @property
    def streaming(self) -> frozenset[int]:
        """Pursuers (sysids) that receive setpoints."""
        return self.members.streaming

    @property
    def team_mask(self) -> np.ndarray:
        """``(Np,)`` read-only: pursuers flying with the team, by slot."""
        return self.members.flying

    @property
    def e_active(self) -> np.ndarray:
        """``(Ne,)`` read-only: targets still to be captured, by slot."""
        return self.members.playing

    def include(self, sysid: int) -> None:
        """Fly ``sysid`` with the team from this tick on (never a released one)."""
        self.members.include(sysid, self.clock.now())

    def exclude(self, sysid: int, reason: str) -> bool:
        """Out of the policy's team (still counted, still streamed level setpoints);
        False when it was not active."""
        return self.members.exclude(sysid, reason, self.clock.now())

    def begin_rejoin(self, sysid: int) -> None:
        self.members.begin_rejoin(sysid, self.clock.now())

    def end_rejoin(self, sysid: int) -> None:
        self.members.end_rejoin(sysid, self.clock.now())

    def release(self, sysid: int, reason: str) -> None:
        """Out for good: no more setpoints, never included again."""
        self.members.release(sysid, reason, self.clock.now())

    def start_streaming(self, *sysids: int) -> None:
        """Setpoints to ``sysids`` from this tick on, each about the heading it has now
        (held until its stream stops)."""
        ids = self.telemetry.pursuer_ids
        yaw = self.telemetry.rpy_enu_rad[0][:, 2]
        for s in sysids:
            if not self.members.is_streaming(s):
                self._heading_rad[ids.index(s)] = yaw[ids.index(s)]
            self.members.start_streaming(s)

    def stop_streaming(self, sysid: int | None = None) -> None:
        """No more setpoints to ``sysid`` (None: to anyone)."""
        self.members.stop_streaming(sysid)
        if sysid is None:
            self._heading_rad[:] = np.nan
        else:
            self._heading_rad[self.telemetry.pursuer_ids.index(sysid)] = np.nan

    def capture(self, slot: int) -> None:
        """Target ``slot`` is captured: it stops playing."""
        self.members.capture(slot)

    def is_active(self, sysid: int) -> bool:
        return self.members.status(sysid) is Status.ACTIVE

    def engage(self) -> None:
        self._engaged = True
        self.t_engage_s = self.clock.now()

    def disengage(self) -> None:
        """Level hover setpoints again (the end of an engagement, while holds go through)."""
        self._engaged = False

    def stop(self) -> None:
        self._stop.set()

    @property
    def t_engagement_s(self) -> float:
        return 0.0 if self.t_engage_s is None else self.clock.now() - self.t_engage_s

    async def run(self) -> None:
        """The loop; returns after :meth:`stop`."""
        clock = self.clock
        t0 = clock.now()
        k = 0
        while not self._stop.is_set():
            deadline = t0 + k * self.period_s
            await clock.sleep_until(deadline)
            if self._stop.is_set():
                break
            late_s = clock.now() - deadline
            if late_s > self.period_s:
                missed = int(late_s // self.period_s)
                self.stats.deadline_misses += missed
                k += missed
            self.stats.jitter_ms.append(max(late_s, 0.0) / clock.speedup * 1e3)
            self.tick()
            k += 1
            over_s = clock.now() - (t0 + k * self.period_s)
            if over_s > 0:
                # This tick ran past the next deadline: count it, skip the deadlines it
                # ate, and start the next tick on the schedule, not late.
                skipped = int(over_s // self.period_s) + 1
                self.stats.overruns += 1
                self.stats.deadline_misses += skipped
                k += skipped

    # ------------------------------------------------------------------ one tick
    def _actions(self, state: TeamState) -> tuple[np.ndarray, Policy]:
        """``(Np, 3)`` float64 actions within bounds: the policy's, or the fallback's; and
        which of the two flew. Called in inference mode (``tick``, ``warm_up``)."""
        if self._pending is not None:
            log.info("policy swapped: %s -> %s", self.policy.name, self._pending.name)
            self.policy, self._pending = self._pending, None
        why: str | None = None
        a: np.ndarray | None = None
        flew: Policy = self.policy
        try:
            act = act_on_active(self.policy, state)
            a, why = self._checked(act, state)
        except Exception as exc:
            self.stats.policy_exceptions += 1
            why = f"raised {type(exc).__name__}: {exc}"
            if self.stats.policy_exceptions <= 5:
                log.exception("policy %s failed", self.policy.name)
        if why is not None or a is None:
            self.stats.policy_errors += 1
            n = self.stats.policy_errors
            if n <= 5 or n % 100 == 0:
                log.warning(
                    "policy %s %s; the rule-based pursuer flies this tick", self.policy.name, why
                )
                if self.on_event is not None:
                    self.on_event(
                        "fallback",
                        f"policy {self.policy.name} {why}: the rule-based pursuer flies "
                        f"this tick ({n} so far)",
                    )
            a = self.fallback.act(state).numpy()
            flew = self.fallback
        out = np.minimum(np.maximum(a[0].astype(np.float64), self._low), self._high)
        if self.drag_ff is not None and not compensates_drag(flew):
            out = self.drag_ff.apply(state, torch.from_numpy(out[None]))[0].numpy()
        return out, flew

    def _checked(self, act: Any, state: TeamState) -> tuple[np.ndarray | None, str | None]:
        """``act`` as numpy (one conversion; the checks in numpy, cheaper than torch ops
        on a few rows), or why it must not fly: shape, non-finite, out of bounds."""
        if not isinstance(act, torch.Tensor) or tuple(act.shape) != tuple(state.p_pos.shape):
            self.stats.policy_exceptions += 1
            return None, f"returned shape {tuple(getattr(act, 'shape', ()))}"
        a = act.detach().cpu().numpy()
        if not np.isfinite(a).all():
            self.stats.policy_nonfinite += 1
            return None, "returned non-finite actions"
        if ((a < self._low_tol) | (a > self._high_tol)).any():
            self.stats.policy_out_of_bounds += 1
            return None, "returned out-of-bound actions"
        return a, None

    @torch.inference_mode()
    def tick(self) -> None:
        # The whole tick in inference mode, not the policy's call alone: the telemetry's
        # tensors, the drag fit and the listeners' copies skip torch's autograd bookkeeping
        # too (nothing on the ground station trains); a tick is synchronous, so the mode
        # never spans an await.
        t_wall, t_cpu = time.perf_counter(), time.thread_time()
        now = self.clock.now()
        for check in self.checks:
            check(now)
        tel = self.telemetry
        active = self.team_mask & tel.fresh(0, now)
        state = tel.team_state(active, self.e_active, self.t_engagement_s)
        # Past the policy the tick stays in numpy (float64, the telemetry's own arrays):
        # one conversion of the policy's output instead of a torch op per small step.
        # Level, heading held, hover thrust: the safe setpoint before OFFBOARD, and for a
        # streaming pursuer outside the team (stale telemetry): it keeps receiving
        # setpoints, so a short telemetry gap does not trip its setpoint-loss failsafe.
        yaw = tel.rpy_enu_rad[0][:, 2]
        level = np.empty((len(yaw), 3))
        level[:, 0], level[:, 1], level[:, 2] = math.pi / 2, yaw, 1.0
        heading = np.where(np.isnan(self._heading_rad), yaw, self._heading_rad)
        if self.engaged:
            asked, flew = self._actions(state)
            safe = self.safety.apply_np(tel.pos_enu_m[0], tel.vel_enu_m_s[0], active, asked)
            self.stats.safety = self.safety.stats.as_dict()
            act = np.where(active[:, None], safe, level)
            self._clip_tilt(act)
            # What is flown: the next tick's drag fit compares it, the compensator's or the
            # one of a policy that cancels drag itself (``drag``: the rule-based pursuer's).
            own_fit = getattr(flew, "drag", None)
            if self.drag_ff is not None or own_fit is not None:
                flown = torch.from_numpy(act[None])
                if self.drag_ff is not None:
                    self.drag_ff.commanded(flown)
                if own_fit is not None:
                    own_fit.commanded(flown)
        else:
            act = level
        self._send(act, heading)
        self.stats.latency_ms.append((time.perf_counter() - t_wall) * 1e3)
        self.stats.cpu_ms.append((time.thread_time() - t_cpu) * 1e3)
        self.stats.ticks += 1
        if self.listeners:
            act_t = torch.from_numpy(act.astype(np.float32))
            for listener in self.listeners:
                listener(state, act_t, now)

    def _send(self, act: np.ndarray, heading: np.ndarray) -> None:
        members = self.members
        if not members.is_streaming_any():
            return
        if self.heading_mode == "thrust":
            heading = act[:, 1]
        q, thrust = attitude_targets(act, self._hover, heading, self._angle_boost)
        boot_ms = int(self.clock.now() * 1e3) & 0xFFFFFFFF
        vehicles = self.registry.vehicles
        # Who is sent to, grouped by link: one batch of frames per link.
        by_link: dict[MavLink, list[tuple[int, Vehicle]]] = {}
        for i, sysid in enumerate(self.telemetry.pursuer_ids):
            if not members.is_streaming(sysid):
                continue
            v = vehicles.get(sysid)
            if v is None or v.released:
                continue
            batch = by_link.get(v.link)
            if batch is None:
                batch = by_link[v.link] = []
            batch.append((i, v))
        for link, batch in by_link.items():
            if self.fast_encode:
                rows = [i for i, _ in batch]
                frames = link.attitude_target.encode_many(
                    boot_ms,
                    [v.sysid for _, v in batch],
                    [v.compid for _, v in batch],
                    ATTITUDE_TYPE_MASK,
                    q[rows],
                    thrust[rows],
                )
                link.send_frames([(f, v.addr) for f, (_, v) in zip(frames, batch, strict=True)])
            else:  # pymavlink's message objects (the benches' --compare baseline)
                ql, tl = q.tolist(), thrust.tolist()
                for i, v in batch:
                    msg = link.mav.set_attitude_target_encode(
                        boot_ms, v.sysid, v.compid, ATTITUDE_TYPE_MASK, ql[i], 0.0, 0.0, 0.0, tl[i]
                    )
                    v.send(msg)
            self.stats.setpoints_sent += len(batch)
