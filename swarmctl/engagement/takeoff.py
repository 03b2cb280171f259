"""Getting the pursuers airborne: wait for them, or (``--takeoff``) fly them up.

:meth:`TakeOff.airborne` returns once every pursuer is armed and flying. Without
``takeoff`` it waits ``airborne_timeout_s`` for someone else to fly them up; with it,
:meth:`TakeOff.take_off` arms each grounded pursuer, takes it off
(MAV_CMD_NAV_TAKEOFF), streams position setpoints to its deployment point in OFFBOARD /
GUIDED until every pursuer is there, then holds, from where the engagement switches in.
"""

from __future__ import annotations

import asyncio
from collections.abc import Callable

import numpy as np

from swarmcore.frames import enu_to_geodetic
from swarmcore.world import BatchedWorld
from swarmctl.engagement.context import EngagementContext
from swarmctl.errors import CommandError, DiscoveryTimeout, EngagementError
from swarmctl.protocol import arm, send_command, send_position_target, set_mode
from swarmctl.registry import Vehicle

__all__ = ["AIRBORNE_MIN_UP_M", "TakeOff"]

MAV_CMD_NAV_TAKEOFF = 22
AIRBORNE_MIN_UP_M = 5.0
MAV_LANDED_STATE_ON_GROUND = 1
POSITION_SETPOINT_HZ = 10.0  # simulated; PX4 leaves OFFBOARD below about 2 Hz


class TakeOff:
    """The take-off phase of one engagement (``eng``)."""

    def __init__(self, eng: EngagementContext) -> None:
        self.eng = eng
        self.taking_off: set[int] = set()  # grounded pursuers the take-off flies
        self._position_targets: dict[int, tuple[float, float, float]] = {}  # sysid -> lat/lon/alt
        self._position_task: asyncio.Task[None] | None = None

    # ------------------------------------------------------------------ airborne state
    def airborne_one(self, v: Vehicle) -> bool:
        """Armed and flying: EXTENDED_SYS_STATE's landed state when the vehicle reports
        one, else at least AIRBORNE_MIN_UP_M above the origin."""
        return v.armed and not self.landed(v)

    def landed(self, v: Vehicle) -> bool:
        if v.landed_state:
            return v.landed_state == MAV_LANDED_STATE_ON_GROUND
        return bool(self.eng.tel.pos_enu_m[0][self.eng.p_index[v.sysid]][2] <= AIRBORNE_MIN_UP_M)

    def not_airborne(self) -> list[int]:
        return [v.sysid for v in self.eng.reg.pursuers() if not self.airborne_one(v)]

    async def airborne(self) -> None:
        eng = self.eng
        grounded = self.not_airborne()
        if not grounded:
            return
        if eng.cfg.takeoff:
            await self.take_off(grounded)
            return
        timeout = eng.cfg.airborne_timeout_s
        eng.event(
            "waiting",
            None,
            f"pursuer(s) {grounded} on the ground (or disarmed): waiting up to {timeout:.0f} s "
            "for them to be airborne (--takeoff flies them up)",
        )
        try:
            await eng.wait_for(self.not_airborne, timeout, "airborne state")
        except DiscoveryTimeout as exc:
            raise EngagementError(
                f"pursuer(s) {exc.missing} still on the ground (or disarmed) after "
                f"{timeout:.0f} s: take them off first, or use --takeoff"
            ) from None

    # ------------------------------------------------------------------ take-off
    def deployment_enu_m(self) -> np.ndarray:
        """``(Np, 3)``: where the scenario deploys each pursuer for ``deployment_seed``
        (the first draw of ``BatchedWorld(scenario, 1, seed)``, as the mock draws it)."""
        world = BatchedWorld(self.eng.sc, 1, seed=self.eng.cfg.deployment_seed)
        return world.p_pos[0].double().numpy()

    def _distance_m(self, sysid: int, target: np.ndarray) -> float:
        pos = self.eng.tel.pos_enu_m[0][self.eng.p_index[sysid]]
        return float(np.linalg.norm(pos - target))

    async def _stream_positions(self) -> None:
        """SET_POSITION_TARGET_GLOBAL_INT to every pursuer in ``_position_targets``."""
        clock = self.eng.b.clock
        t0 = clock.now()
        period = 1.0 / POSITION_SETPOINT_HZ
        k = 0
        while True:
            boot_ms = round((clock.now() - t0) * 1000.0)
            for sysid, (lat, lon, alt) in list(self._position_targets.items()):
                send_position_target(self.eng.reg.vehicles[sysid], lat, lon, alt, boot_ms)
            k += 1
            await clock.sleep_until(t0 + k * period)

    def stop_positions(self) -> None:
        self._position_targets.clear()
        task, self._position_task = self._position_task, None
        if task is not None:
            task.cancel()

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
        eng = self.eng
        cfg, reg, tel = eng.cfg, eng.reg, eng.tel
        if not cfg.allow_arm:
            raise EngagementError(
                f"--takeoff would arm and fly pursuer(s) {grounded}: these are not the "
                "embedded mock's vehicles; add --live"
            )
        targets = self.deployment_enu_m()
        origin = eng.sc.origin
        tol = cfg.deploy_tolerance_m
        clock = eng.b.clock
        deadline = clock.now() + cfg.takeoff_timeout_s
        eng.event(
            "takeoff",
            None,
            f"pursuers {grounded}: take-off and flight to the deployment of seed "
            f"{cfg.deployment_seed} (within {tol:.0f} m)",
        )

        async def until(pred: Callable[[], bool]) -> bool:
            while not pred():
                if clock.now() >= deadline:
                    return False
                await clock.sleep(0.1, min_wall_s=0.01)
            return True

        async def one(sysid: int) -> None:
            v = reg.vehicles[sysid]
            ap = v.autopilot
            assert ap is not None  # checked in discover()
            i = eng.p_index[sysid]
            e, n, u = (float(x) for x in targets[i])
            eng.commanded.add(sysid)
            try:
                first = ap.takeoff_first_mode()
                if first is not None and v.custom_mode != first.custom_mode:
                    await set_mode(reg, v, first, policy=cfg.commands)
                if not v.armed:
                    await arm(reg, v, policy=cfg.commands)
                    eng.event("armed", sysid, f"armed on the ground in {v.mode_name}")
                here = tel.pos_enu_m[0][i]
                # A deployment on the floor still climbs: a take-off must go up.
                climb_to = max(u, float(here[2]) + AIRBORNE_MIN_UP_M)
                _, _, amsl = enu_to_geodetic(float(here[0]), float(here[1]), climb_to, origin)
                await send_command(
                    reg,
                    v,
                    MAV_CMD_NAV_TAKEOFF,
                    ap.takeoff_params(amsl, climb_to),
                    policy=cfg.commands,
                )
            except CommandError as exc:
                raise EngagementError(f"pursuer {sysid}: take-off refused: {exc}") from None
            eng.event("takeoff", sysid, f"climbing to {climb_to:.0f} m")
            if not await until(lambda: tel.pos_enu_m[0][i][2] >= climb_to - tol):
                return  # the deployment wait below names it
            eng.event("climbed", sysid, f"at {tel.pos_enu_m[0][i][2]:.0f} m")
            self._position_targets[sysid] = enu_to_geodetic(e, n, u, origin)
            if self._position_task is None:
                self._position_task = asyncio.create_task(self._stream_positions())
            await clock.sleep(cfg.stream_before_s)  # a live stream before OFFBOARD
            try:
                await eng.set_mode_retrying(v, ap.offboard_mode())
            except CommandError as exc:
                raise EngagementError(
                    f"pursuer {sysid}: cannot enter {ap.offboard_mode().name} to fly to its "
                    f"deployment: {exc}"
                ) from None
            deploying.add(sysid)
            eng.event("deploying", sysid, f"to {e:.0f}, {n:.0f}, {u:.0f} m ENU")

        def offboard(s: int) -> bool:
            v = reg.vehicles[s]
            return v.autopilot is not None and v.autopilot.is_offboard(v.custom_mode)

        def lagging() -> list[int]:
            return [
                s
                for s in grounded
                if s not in self._position_targets
                or self._distance_m(s, targets[eng.p_index[s]]) > tol
                or not offboard(s)
            ]

        def left_offboard() -> list[int]:
            return [s for s in sorted(deploying) if not offboard(s)]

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
                    f"{s}: {self._distance_m(s, targets[eng.p_index[s]]):.0f} m" for s in late
                )
                raise EngagementError(
                    f"pursuer(s) {late} not within {tol:.0f} m of their deployment after "
                    f"{cfg.takeoff_timeout_s:.0f} s ({far})"
                )
            gone = left_offboard()
            if gone:
                # A pilot or the vehicle's own failsafe (PX4: setpoints lost) took it: the
                # bridge never switches it back by itself.
                modes = ", ".join(f"{s}: {reg.vehicles[s].mode_name}" for s in gone)
                raise EngagementError(
                    f"pursuer(s) {gone} left OFFBOARD/GUIDED while flying to their "
                    f"deployment ({modes}): pilot or failsafe"
                )
            for sysid in grounded:
                v = reg.vehicles[sysid]
                assert v.autopilot is not None
                try:
                    await set_mode(reg, v, v.autopilot.hold_mode(), policy=cfg.commands)
                except CommandError as exc:
                    raise EngagementError(
                        f"pursuer {sysid}: cannot hold at its deployment: {exc}"
                    ) from None
                d = self._distance_m(sysid, targets[eng.p_index[sysid]])
                eng.event("deployed", sysid, f"{d:.1f} m from its deployment point, holding")
        finally:
            for t in tasks:
                t.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)
            self.stop_positions()
