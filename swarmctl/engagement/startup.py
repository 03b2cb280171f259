"""Start-up: wait for every vehicle to be ready, then read the parameters that matter.

**Ready** means, per vehicle (its streams requested by :mod:`swarmctl.streams` on its first
heartbeat): a fresh position (GLOBAL_POSITION_INT); an estimator that says it has one
(EKF_STATUS_REPORT on ArduPilot, ESTIMATOR_STATUS on PX4: attitude, horizontal velocity,
absolute horizontal and vertical position, not in constant-position mode without GNSS
aiding, not uninitialised or glitching; where neither is reported, SYS_STATUS's AHRS health
bit); and, for a pursuer whose HOME_POSITION request (MAV_CMD_REQUEST_MESSAGE) was
accepted, a home. The wait runs on
the vehicles' clock for ``position_timeout_s`` (90 s by default: ArduPilot needs about 40 s
of its time from power-up to an EKF origin), with a progress event every
``PROGRESS_EVERY_S`` naming the laggards and what each lacks; a timeout ends the start-up
with an error that names them (nothing has been armed yet).

**Parameters** (PARAM_REQUEST_READ), per pursuer: the hover thrust (``MOT_THST_HOVER``,
``MPC_THR_HOVER``), the tilt limit (``ANGLE_MAX`` in centi-degrees on ArduPilot,
``MPC_TILTMAX_AIR`` in degrees on PX4) and, on ArduPilot, ``ATC_ANGLE_BOOST`` (whether it
divides the setpoint's thrust by the tilt's cosine: see :mod:`swarmctl.controller`). Names
that changed between releases are tried newest first: ArduPilot 4.7 (2025) renamed
``ANGLE_MAX`` (centi-degrees) to ``ATC_ANGLE_MAX`` (degrees), so Copter's tilt is
``ATC_ANGLE_MAX``, else ``ANGLE_MAX``. Each value is shown as an event; the tilt limit caps
the commanded tilt (the controller clips to the smaller of the scenario's and the
vehicle's).
"""

from __future__ import annotations

import asyncio
import math

from swarmctl.engagement.context import EngagementContext
from swarmctl.errors import EngagementError, ParamError
from swarmctl.protocol import read_param
from swarmctl.registry import Vehicle

__all__ = ["ESTIMATOR_NEEDED", "Startup", "estimator_lacks"]

# EKF_STATUS_FLAGS (ArduPilot) and ESTIMATOR_STATUS_FLAGS (PX4) share these bits.
EKF_ATTITUDE = 1
EKF_VELOCITY_HORIZ = 2
EKF_POS_HORIZ_ABS = 16
EKF_POS_VERT_ABS = 32
EKF_CONST_POS_MODE = 128
EKF_PRED_POS_HORIZ_ABS = 512  # PX4: GNSS (or auxiliary global) position fused
EKF_UNINITIALIZED_OR_GPS_GLITCH = 1024  # ArduPilot: uninitialised; PX4: GPS glitch
EKF_GPS_GLITCHING = 32768  # ArduPilot
ESTIMATOR_NEEDED = {
    EKF_ATTITUDE: "attitude",
    EKF_VELOCITY_HORIZ: "horizontal velocity",
    EKF_POS_HORIZ_ABS: "absolute horizontal position",
    EKF_POS_VERT_ABS: "absolute vertical position",
}
ESTIMATOR_BAD = {
    EKF_CONST_POS_MODE: "constant-position mode",
    EKF_UNINITIALIZED_OR_GPS_GLITCH: "uninitialised / GPS glitch",
    EKF_GPS_GLITCHING: "GPS glitching",
}
MAV_SYS_STATUS_AHRS = 0x200000
PROGRESS_EVERY_S = 10.0
HOVER_RANGE = (0.05, 0.95)


def estimator_lacks(flags: int) -> list[str]:
    """What an EKF_STATUS_REPORT / ESTIMATOR_STATUS ``flags`` word lacks for flight.

    Constant-position mode counts only without GNSS aiding (``PRED_POS_HORIZ_ABS``):
    PX4's EKF2 sets the bit whenever the vehicle is at rest, GNSS fused or not
    (``Ekf::get_ekf_soln_status``: ``const_pos_mode = fake_pos || valid_fake_pos ||
    vehicle_at_rest``), so a stock PX4 on the ground reports 0x03ff, every bit up to
    ``PRED_POS_HORIZ_ABS``, when it is ready to arm. ArduPilot's EKF3 sets it only with
    no aiding at all (``NavEKF3_core::getFilterStatus``: ``PV_AidingMode == AID_NONE``),
    when its ``pred_horiz_pos_abs`` (``= horiz_pos_abs``) is clear.
    """
    out = [f"no {what}" for bit, what in ESTIMATOR_NEEDED.items() if not flags & bit]
    bad = dict(ESTIMATOR_BAD)
    if flags & EKF_PRED_POS_HORIZ_ABS:
        del bad[EKF_CONST_POS_MODE]  # at rest with GNSS: PX4's ready vehicle
    return out + [what for bit, what in bad.items() if flags & bit]


class Startup:
    """Readiness and parameters for one engagement (``eng``)."""

    def __init__(self, eng: EngagementContext) -> None:
        self.eng = eng

    # ------------------------------------------------------------------ readiness
    def lacks(self, sysid: int, now_s: float) -> list[str]:
        """What ``sysid`` still lacks to be ready (empty: ready)."""
        eng = self.eng
        out: list[str] = []
        v = eng.reg.vehicles.get(sysid)
        if not eng.tel.fresh_one(sysid, now_s):
            missing = eng.b.streams.lacking(sysid) if v is not None else []
            streams = f" (streams: {'; '.join(missing)})" if missing else ""
            out.append(f"a position (GLOBAL_POSITION_INT){streams}")
        if v is None:
            return out  # an ADS-B target: its position is all there is
        if v.ekf_flags is not None:
            bad = estimator_lacks(v.ekf_flags)
            if bad:
                out.append(f"an EKF position (flags 0x{v.ekf_flags:04x}: {', '.join(bad)})")
        elif v.sensors is not None:
            present, _, health = v.sensors
            if present & MAV_SYS_STATUS_AHRS and not health & MAV_SYS_STATUS_AHRS:
                out.append("a healthy AHRS (SYS_STATUS)")
        vs = eng.b.streams.vehicles.get(sysid)
        # Home: awaited once the vehicle accepted to send it (the request goes out first
        # on its first heartbeat; one that refuses or never answers has none to give).
        home_asked = v.role == "pursuer" and vs is not None and vs.home_result == "accepted"
        if home_asked and v.home is None:
            out.append("a home (HOME_POSITION)")
        return out

    async def wait_ready(self) -> None:
        eng = self.eng
        clock = eng.b.clock
        timeout = eng.cfg.position_timeout_s
        t0 = clock.now()
        next_progress = t0 + PROGRESS_EVERY_S
        while True:
            now = clock.now()
            lacking = {s: self.lacks(s, now) for s in eng.reg.tracked_ids()}
            lacking = {s: why for s, why in lacking.items() if why}
            if not lacking:
                eng.event(
                    "ready",
                    None,
                    f"every vehicle ready after {now - t0:.1f} s (EKF, position, home)",
                )
                return
            text = "; ".join(f"{s}: {', '.join(why)}" for s, why in sorted(lacking.items()))
            if now - t0 >= timeout:
                raise EngagementError(
                    f"vehicle(s) {sorted(lacking)} not ready after {timeout:.0f} s ({text}); "
                    "nothing was armed"
                )
            if now >= next_progress:
                next_progress += PROGRESS_EVERY_S
                eng.event(
                    "booting",
                    None,
                    f"{now - t0:.0f} of {timeout:.0f} s: waiting for {sorted(lacking)} ({text})",
                )
            await clock.sleep(0.1, min_wall_s=0.01)

    # ------------------------------------------------------------------ parameters
    async def _read_first(self, v: Vehicle, names: tuple[str, ...]) -> tuple[str, float]:
        """The first of ``names`` (newest first) that ``v`` answers; all are asked at
        once, as an autopilot stays silent about a name it does not know."""
        got = await asyncio.gather(
            *(read_param(self.eng.reg, v, n, policy=self.eng.cfg.commands) for n in names),
            return_exceptions=True,
        )
        for name, value in zip(names, got, strict=True):
            if isinstance(value, float | int):
                return name, float(value)
        for value in got:
            if not isinstance(value, ParamError):
                raise value  # type: ignore[misc]
        why = "; ".join(str(e) for e in got)
        raise ParamError(v.sysid, " / ".join(names), why or "no name to try")

    async def read_parameters(self) -> None:
        eng = self.eng

        async def one(v: Vehicle) -> None:
            ap = v.autopilot
            assert ap is not None  # checked in discover()
            hover, tilt_read, boost_read = await asyncio.gather(
                self._read_first(v, ap.hover_params),
                self._read_first(v, tuple(n for n, _ in ap.tilt_params)),
                self._read_first(v, ap.angle_boost_params),
                return_exceptions=True,
            )
            try:
                if isinstance(hover, BaseException):
                    raise hover
                name, h = hover
                shown = f"{name} {h:.3f}"
            except ParamError as exc:
                h = eng.sc.pursuer.hover_thrust
                shown = f"hover thrust unread ({exc}); the scenario's {h:.3f}"
            lo, hi = HOVER_RANGE
            if not (math.isfinite(h) and lo <= h <= hi):
                raise EngagementError(
                    f"pursuer {v.sysid}: {ap.hover_param} = {h} is "
                    f"not a plausible hover thrust ({lo}..{hi})"
                )
            v.hover_thrust = h
            eng.ctl.set_hover_thrust(v.sysid, h)
            try:
                if isinstance(tilt_read, BaseException):
                    raise tilt_read
                name, raw = tilt_read
                tilt = raw * dict(ap.tilt_params)[name]
                if not (math.isfinite(tilt) and 5.0 <= tilt <= 90.0):
                    raise EngagementError(
                        f"pursuer {v.sysid}: {name} = {raw} is not a plausible tilt limit"
                    )
                v.tilt_max_deg = tilt
                eng.ctl.set_tilt_limit(v.sysid, tilt)
                shown += f", {name} {raw:g} (tilt limit {tilt:.1f} deg)"
            except ParamError as exc:
                shown += f"; tilt limit unread ({exc}): the scenario's"
            if ap.angle_boost_params:
                if isinstance(boost_read, tuple):
                    name, boost = boost_read
                    eng.ctl.set_angle_boost(v.sysid, boost != 0)
                    how = "thrust times cos(tilt)" if boost != 0 else "thrust as is"
                    shown += f", {name} {boost:g} ({how})"
                elif isinstance(boost_read, ParamError):
                    shown += f"; angle boost unread ({boost_read}): thrust as is"
                else:
                    raise boost_read
            eng.event("param", v.sysid, shown)

        await asyncio.gather(*(one(v) for v in eng.reg.pursuers()))
