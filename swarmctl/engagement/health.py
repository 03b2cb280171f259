"""Link health during an engagement: stale pursuers, lost ones, their failsafes, rejoins.

:meth:`LinkHealth.check` is one of the controller's ``checks``: it runs at the start of
every tick, before the tick's state is built, so what it decides flies on that tick.

A pursuer whose positions go stale is excluded from the team (it keeps receiving level
hover setpoints, so a short gap does not trip its setpoint-loss failsafe); stale for a
whole ``heartbeat_timeout_s``, it is lost: no more setpoints, its own failsafe holds it.
When its telemetry and a heartbeat come back it rejoins, switched into OFFBOARD / GUIDED
again if its failsafe took it to hold; any other mode means a pilot: it is released. Too
few pursuers with live telemetry for a whole heartbeat timeout aborts the engagement.
Every membership change goes through the controller's methods; the reason ``stale``
and the time it went stale are the membership's own record.
"""

from __future__ import annotations

import asyncio
import math

from swarmctl.engagement.context import EngagementContext
from swarmctl.errors import CommandError
from swarmctl.membership import Status
from swarmctl.protocol import set_mode
from swarmctl.registry import Vehicle

__all__ = ["STALE", "LinkHealth"]

STALE = "stale"
FAILSAFE = "failsafe"


class LinkHealth:
    """Watches the team's links for one engagement (``eng``)."""

    def __init__(self, eng: EngagementContext) -> None:
        self.eng = eng
        self._back_at: dict[int, float] = {}  # sysid -> when it last rejoined
        self._undermanned_since: float | None = None
        self.tasks: list[asyncio.Task[None]] = []

    def _stale_since(self, sysid: int) -> float | None:
        m = self.eng.ctl.members[sysid]
        return m.since_s if m.status is Status.EXCLUDED and m.reason == STALE else None

    def on_mode(self, v: Vehicle, old: int, new: int) -> bool:
        """A team member left OFFBOARD/GUIDED; True when that is its offboard-loss
        failsafe after a telemetry gap (it rejoins later) or the rejoin task watches it,
        False when it is someone else's doing (the caller releases it)."""
        eng = self.eng
        assert v.autopilot is not None
        status = eng.ctl.members.status(v.sysid)
        back_s = eng.b.clock.now() - self._back_at.get(v.sysid, -math.inf)
        stale = self._stale_since(v.sysid) is not None
        gap = stale or back_s < eng.cfg.heartbeat_timeout_s
        if gap and v.autopilot.is_hold(new):
            # Its setpoints stopped with its telemetry: this is the vehicle's own
            # offboard-loss failsafe, not a pilot. It rejoins when its link is back.
            eng.ctl.exclude(v.sysid, FAILSAFE)
            eng.event(
                "failsafe",
                v.sysid,
                f"{v.autopilot.mode_name(new)} by its offboard-loss failsafe after a "
                "telemetry gap: rejoins when its link is back",
            )
            if not stale and status is not Status.REJOINING:
                self._start_rejoin(v)
            return True
        return status is Status.REJOINING  # the rejoin task watches the mode itself

    def check(self, now_s: float) -> None:
        eng = self.eng
        ctl, cfg = eng.ctl, eng.cfg
        if not ctl.engaged or eng.outcome is not None:
            return
        fresh = eng.tel.fresh(0, now_s)
        for sysid in sorted(eng.team):
            v = eng.reg.vehicles[sysid]
            status = ctl.members.status(sysid)
            since = self._stale_since(sysid)
            # Positions decide: a late heartbeat alone (1 Hz, easily delayed) is no reason
            # to drop a pursuer whose telemetry is flowing; a dead link stops both.
            stale = not fresh[eng.p_index[sysid]]
            if stale and status is Status.ACTIVE:
                # Out of the team, but still streamed (level, hover thrust) for a while: a
                # short gap must not trip the vehicle's own setpoint-loss failsafe.
                ctl.exclude(sysid, STALE)
                eng.event(
                    "stale",
                    sysid,
                    f"no telemetry for {eng.tel.position_age_s(sysid, now_s):.1f} s"
                    f" (heartbeat {now_s - v.t_heartbeat_s:.1f} s): out of the team",
                )
            elif (
                stale
                and since is not None
                and ctl.members.is_streaming(sysid)
                and now_s - since > cfg.heartbeat_timeout_s
            ):
                # Lost: no more setpoints. A vehicle whose position we do not know is
                # better off in its own failsafe (PX4 holds position after COM_OF_LOSS_T)
                # than coasting on blind attitude setpoints.
                ctl.stop_streaming(sysid)
                eng.event(
                    "lost",
                    sysid,
                    f"no usable telemetry for {cfg.heartbeat_timeout_s:.0f} s: no more "
                    "setpoints (its own failsafe holds it); rejoins if its link comes back",
                )
            elif not stale and since is not None and v.t_heartbeat_s > since:
                # Back: positions again and a heartbeat since it went stale (so the mode
                # we know is its mode now, not the one from before the gap).
                self._start_rejoin(v)
        # A stale vehicle stays counted in the team until it is released; the capture rule
        # only counts fresh ones (TeamState.p_active).
        n_fresh = len(ctl.members.ids(Status.ACTIVE))
        if n_fresh >= eng.sc.capture.count:
            self._undermanned_since = None
            return
        # Telemetry gaps come and go (a radio fade, a stalled host): give up only when too
        # few pursuers have had live telemetry for a whole heartbeat timeout.
        if self._undermanned_since is None:
            self._undermanned_since = now_s
        elif now_s - self._undermanned_since > cfg.heartbeat_timeout_s:
            eng.finish(
                "aborted",
                f"only {n_fresh} pursuer(s) with live telemetry; the capture "
                f"rule needs {eng.sc.capture.count}",
            )

    def _start_rejoin(self, v: Vehicle) -> None:
        self.eng.ctl.begin_rejoin(v.sysid)
        self.tasks.append(asyncio.get_running_loop().create_task(self._rejoin(v)))

    async def _rejoin(self, v: Vehicle) -> None:
        """A lost pursuer whose link is back: into OFFBOARD again if its failsafe took it
        to hold, then back in the team; a pilot's mode (anything else) releases it."""
        eng = self.eng
        ctl = eng.ctl
        assert v.autopilot is not None  # only pursuers with a profile are in the team
        try:
            if eng.outcome is not None or v.released:
                return
            if not v.autopilot.is_offboard(v.custom_mode):
                if not v.autopilot.is_hold(v.custom_mode):
                    eng.release(v, f"back in {v.mode_name} (not its failsafe): released")
                    return
                ctl.start_streaming(v.sysid)  # level setpoints first, as PX4 wants
                await eng.b.clock.sleep(eng.cfg.stream_before_s)
                if eng.outcome is not None or v.released:
                    return  # ended meanwhile: hold_all holds it, never switch it back in
                try:
                    await set_mode(eng.reg, v, v.autopilot.offboard_mode(), policy=eng.cfg.commands)
                except CommandError as exc:
                    eng.release(v, f"link back but cannot re-enter offboard: {exc}")
                    return
                if eng.outcome is not None:
                    return
            ctl.start_streaming(v.sysid)
            ctl.include(v.sysid)
            self._back_at[v.sysid] = eng.b.clock.now()
            eng.event("rejoined", v.sysid, f"telemetry back, in {v.mode_name}: rejoins the team")
        finally:
            ctl.end_rejoin(v.sysid)  # no-op when it rejoined or was released
