"""``MockSitl``: every vehicle of a scenario as its own MAVLink 2 system, in one loop.

Usage (the bridge embeds it exactly like this in ``swarmctl engage``)::

    async with MockSitl(scenario, seed=0, speedup=10.0, gcs=("127.0.0.1", 14550),
                        api_base_port=14540, clock=clock) as sitl:
        sitl.gcs_local_port        # where the shared GCS link listens (reply here)
        sitl.api_local_ports       # {pursuer sysid: port of its own API link}
        sitl.pursuer_ids, sitl.evader_ids
        sitl.truth()               # the world's true TeamState (batch of 1)

Pursuers are system ids 1..N, evaders 101... Each pursuer is a PX4 (or ArduPilot
Copter) multicopter: it answers on the shared link (sending to ``gcs``) and, with
``api_base_port``, on its own link that sends to ``127.0.0.1:api_base_port + i`` (PX4's
multi-vehicle SITL layout: instance i's API link goes to 14540 + i). Evaders publish on
the shared link only.

One task steps the world at ``scenario.timing.dt_s`` of simulated time on absolute
deadlines of the shared clock (``ScaledClock``, or the lockstep ``VirtualClock``) and
sends every telemetry stream on its own absolute schedule; incoming datagrams are
handled as they arrive. Nothing blocks the loop.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
from collections.abc import Callable, Mapping
from typing import Any, Literal, TypeVar

import numpy as np
import torch

from sitl_mock.mavlink.adsb import DEFAULT_ADSB_RATE_HZ, AdsbEvader
from sitl_mock.mavlink.autopilots import profile_named
from sitl_mock.mavlink.dialect import mavlink
from sitl_mock.mavlink.endpoints import Address, LinkCounters, UdpLink
from sitl_mock.mavlink.errors import SitlConfigError
from sitl_mock.mavlink.faults import FaultConfig, FaultInjector, checked_fault_config
from sitl_mock.mavlink.physics import Dynamics, autopilot_actions, free_flight
from sitl_mock.mavlink.pursuer import PursuerVehicle, boot_options
from sitl_mock.mavlink.streams import rates_by_id
from sitl_mock.mavlink.telemetry import shifted, world_snapshots
from sitl_mock.mavlink.vehicle import EvaderVehicle, SimVehicle, vehicle_totals
from swarmcore.clock import Clock, ScaledClock
from swarmcore.multirotor import AirframeConfig
from swarmcore.scenario import Scenario
from swarmcore.signing import Signer, SigningConfig, SigningError, Verifier
from swarmcore.world import BatchedWorld, Outcome, TeamState

__all__ = ["DEFAULT_EVADER_RATES_HZ", "DEFAULT_PURSUER_RATES_HZ", "EVADER_SYSID_BASE", "MockSitl"]

log = logging.getLogger(__name__)
T = TypeVar("T")

EVADER_SYSID_BASE = 101
# Simulated rates, as PX4's default "onboard"/"normal" link profiles roughly stream them.
DEFAULT_PURSUER_RATES_HZ: dict[str, float] = {
    "HEARTBEAT": 1.0,
    "GLOBAL_POSITION_INT": 10.0,
    "ATTITUDE": 10.0,
    "LOCAL_POSITION_NED": 10.0,
    "SYS_STATUS": 1.0,
    "EXTENDED_SYS_STATE": 1.0,
}
DEFAULT_EVADER_RATES_HZ: dict[str, float] = {
    "HEARTBEAT": 1.0,
    "GLOBAL_POSITION_INT": 10.0,
    "ATTITUDE": 10.0,
}
MAX_CATCHUP_STEPS = 50
STREAM_CATCHUP_S = 0.5  # simulated  # after a stall, run at most this many world steps back to back


class MockSitl:
    """The whole simulated fleet of one scenario; an async context manager (not reentrant)."""

    #: lockstep: a vehicle's telemetry of one pass in one datagram (False: one each)
    pack_datagrams = True

    def __init__(
        self,
        scenario: Scenario,
        *,
        seed: int = 0,
        speedup: float = 1.0,
        gcs: Address | None = ("127.0.0.1", 14550),
        api_base_port: int | None = None,
        clock: Clock | None = None,
        autopilot: Literal["px4", "ardupilot"] = "px4",
        bind_host: str = "127.0.0.1",
        gcs_bind_port: int = 0,
        pursuer_rates_hz: Mapping[str, float] | None = None,
        evader_rates_hz: Mapping[str, float] | None = None,
        keep_flying: bool = True,
        signing_key: bytes | None = None,
        signing_link_id: int = 0,
        faults: FaultConfig | Mapping[str, Any] | None = None,
        adsb: bool = False,
        adsb_rate_hz: float = DEFAULT_ADSB_RATE_HZ,
        start_on_engage: bool = False,
        grounded: bool = False,
        streams: Literal["on-request", "always"] | None = None,
        ekf_boot_s: float | None = None,
        dynamics: Dynamics = "pointmass",
        airframe: AirframeConfig | None = None,
    ) -> None:
        """
        ``gcs``: where the shared link sends (None: only to peers that wrote to it).
        ``api_base_port``: pursuer i (sysid i+1) sends its own link to
        ``127.0.0.1:api_base_port + i``; None: no per-vehicle links.
        ``clock``: share a clock with an embedding bridge (then ``speedup`` must match
        or be left at 1.0). ``gcs_bind_port``: the shared link's local port (0: any).
        ``*_rates_hz``: stream rates by message name, simulated Hz, over the defaults.
        ``keep_flying``: after the episode ends (capture, escape, timeout) the world
        freezes; with this, pursuers keep flying their autopilot's demands.
        ``signing_key``: 32 bytes; every outgoing frame signed (link id
        ``signing_link_id``), every incoming one verified: unsigned, MAVLink 1, wrongly
        signed and replayed frames are dropped and counted (``swarmcore.signing``).
        ``faults``: a :class:`~sitl_mock.mavlink.faults.FaultConfig` (or its fields as
        a mapping): loss, latency, telemetry rate drop, dead links, refused mode
        changes, GPS glitches, in simulated time with their own seeded generator.
        ``adsb``: evaders are no MAVLink systems; pursuer 1's ADS-B receiver reports
        each as ADSB_VEHICLE (ICAO ``ADSB_ICAO_BASE + j``) at ``adsb_rate_hz``
        (simulated Hz), under its own system id (``sitl_mock.mavlink.adsb``).
        ``start_on_engage``: the world (evaders included) stays paused, telemetry still
        flowing, until the first pursuer flies an attitude setpoint in OFFBOARD/GUIDED;
        so an engagement starts from the scenario's deployment exactly as the batched
        world starts an episode, and the evaders get no head start while a ground
        station discovers the fleet and switches modes.
        ``streams``: ``"always"`` streams the rates from boot; ``"on-request"`` sends
        only HEARTBEAT until a ground station asks (SET_MESSAGE_INTERVAL, or ArduPilot's
        REQUEST_DATA_STREAM); None: as the stock autopilot (ArduPilot on request, PX4
        always).
        ``ekf_boot_s``: simulated seconds after boot until a pursuer's EKF has a
        position: no position, home, arming or position modes before. None: the
        profile's cold boot when ``streams="on-request"`` is given (ArduCopter 40 s),
        else 0 (booted).
        ``dynamics``: the pursuers fly the point mass or ``"multirotor"`` (its
        ``airframe``: top speed, rate limits, ... of ``swarmcore.multirotor``).
        ``grounded``: pursuers start landed, disarmed, on the floor below their
        deployment positions (``deployment_enu_m``); a ground station arms them, takes
        them off (MAV_CMD_NAV_TAKEOFF) and flies them up with position setpoints. It
        implies ``start_on_engage`` for the evaders: they stay frozen while the pursuers
        take off and fly (free flight), until the first attitude setpoint.
        """
        if not (isinstance(speedup, int | float) and math.isfinite(speedup) and speedup > 0):
            raise SitlConfigError("speedup", speedup, "must be a positive number")
        if clock is not None and speedup not in (1.0, clock.speedup):
            raise SitlConfigError(
                "speedup", speedup, f"differs from the shared clock's {clock.speedup}"
            )
        try:
            self.profile = profile_named(autopilot)
        except KeyError:
            raise SitlConfigError("autopilot", autopilot, "must be 'px4' or 'ardupilot'") from None
        n_p = scenario.n_pursuers
        if n_p > EVADER_SYSID_BASE - 1 or scenario.n_evaders > 255 - EVADER_SYSID_BASE + 1:
            raise SitlConfigError(
                "scenario", scenario.name, "too many vehicles for MAVLink system ids"
            )
        if api_base_port is not None and not 1 <= api_base_port <= 65535 - n_p:
            raise SitlConfigError(
                "api_base_port", api_base_port, f"ports up to +{n_p - 1} must be valid"
            )
        if not 0 <= gcs_bind_port <= 65535:
            raise SitlConfigError("gcs_bind_port", gcs_bind_port, "not a UDP port")
        policy, boot_s = boot_options(self.profile, streams, ekf_boot_s)
        p_rates = rates_by_id(
            {
                **DEFAULT_PURSUER_RATES_HZ,
                **dict(self.profile.extra_rates_hz),
                **(pursuer_rates_hz or {}),
            },
            "pursuer_rates_hz",
        )
        e_rates = rates_by_id(
            {**DEFAULT_EVADER_RATES_HZ, **(evader_rates_hz or {})}, "evader_rates_hz"
        )
        signing = None
        if signing_key is not None:
            try:
                signing = SigningConfig(signing_key, signing_link_id)
            except SigningError as exc:
                raise SitlConfigError("signing_key", "<secret>", str(exc)) from None
        fault_cfg = checked_fault_config(
            faults,
            range(1, n_p + 1),
            range(EVADER_SYSID_BASE, EVADER_SYSID_BASE + scenario.n_evaders),
        )
        if adsb and not (math.isfinite(adsb_rate_hz) and 0 < adsb_rate_hz <= 100):
            raise SitlConfigError("adsb_rate_hz", adsb_rate_hz, "must be in (0, 100] Hz")

        self.scenario = scenario
        self.seed = seed
        self.clock = clock if clock is not None else ScaledClock(speedup)
        self.gcs = gcs
        self.api_base_port = api_base_port
        self.keep_flying = keep_flying
        self.grounded = grounded
        self.start_on_engage = start_on_engage or grounded
        self._engaged = not self.start_on_engage
        # Where the deployment puts each pursuer ((Np, 3) ENU): a grounded start sits
        # below it, and a ground station flies each one up to it.
        self.deployment_enu_m: torch.Tensor | None = None
        self._last_kinds: list[str] = []
        self._bind_host = bind_host
        self._gcs_bind_port = gcs_bind_port
        self.signing = signing
        self.signer = Signer(signing) if signing is not None else None
        self.verifier = Verifier(signing) if signing is not None else None
        self.fault_config = fault_cfg
        self.faults = (
            FaultInjector(fault_cfg, seed + 7919, self.clock) if fault_cfg.active else None
        )
        try:
            with torch.inference_mode():  # see _guarded_step
                self.world = BatchedWorld(
                    scenario, 1, seed=seed, dynamics=dynamics, airframe=airframe
                )
        except ValueError as exc:
            raise SitlConfigError("dynamics", dynamics, str(exc)) from None
        self.dynamics = self.world.multirotor  # None: the point mass
        floor = scenario.arena.alt_min_m
        hover = scenario.pursuer.hover_thrust
        self.pursuers = [
            PursuerVehicle(
                i + 1,
                i,
                self.profile,
                hover,
                p_rates,
                floor,
                ceiling_m=scenario.arena.alt_max_m,
                origin=scenario.origin,
                streams=policy,
                ekf_boot_s=boot_s,
                tilt_max_deg=scenario.pursuer.tilt_max_deg,
            )
            for i in range(n_p)
        ]
        self.adsb = adsb
        self.evaders: list[EvaderVehicle] = [
            AdsbEvader(EVADER_SYSID_BASE + j, j, adsb_rate_hz)
            if adsb
            else EvaderVehicle(EVADER_SYSID_BASE + j, j, e_rates)
            for j in range(scenario.n_evaders)
        ]
        self.vehicles: list[SimVehicle] = [*self.pursuers, *self.evaders]
        for v in self.vehicles:
            v.encoder.signer = self.signer
        if adsb:
            # The receiver is pursuer 1's: its reports share that vehicle's identity,
            # sequence and links (the outputs list itself, so links added later count).
            for e in self.evaders:
                e.encoder = self.pursuers[0].encoder
                e.outputs = self.pursuers[0].outputs
        for p in self.pursuers:
            p.refuse_modes = p.system_id in fault_cfg.refuse_modes
        self._by_id: dict[int, SimVehicle] = {v.system_id: v for v in self.vehicles}
        self._shared: UdpLink | None = None
        self._api: dict[int, UdpLink] = {}
        self._link_vehicles: dict[int, dict[int, SimVehicle]] = {}
        self._task: asyncio.Task[None] | None = None
        self._lockstep = bool(getattr(self.clock, "lockstep", False))
        self._t0_s = 0.0
        # Boot seconds of the pass now running: a loop pass, or one inbound message, acts
        # at one instant (dead links judge a message by the time it is stamped with).
        self._instant_s = 0.0
        self._next_step_s = 0.0
        self._prev_rpy: np.ndarray | None = None
        self.sim_steps = 0
        self.steps_run = 0  # every pass of the world's step, engaged or not (tests wait on it)
        self.free_flight_steps = 0
        self.late_steps = 0  # world steps run late by more than one step
        self.skipped_steps = 0  # world steps dropped after a stall
        self.missed_stream_slots = 0
        self.step_errors = 0
        self.echo_dropped = 0
        self.not_for_us = 0
        self._entered = False

    # ------------------------------------------------------------ public views
    @property
    def pursuer_ids(self) -> list[int]:
        return [v.system_id for v in self.pursuers]

    @property
    def evader_ids(self) -> list[int]:
        return [v.system_id for v in self.evaders]

    @property
    def gcs_local_port(self) -> int:
        """Local port of the shared link (every vehicle answers there, by system id)."""
        return self._require(self._shared).local_address[1]

    @property
    def api_local_ports(self) -> dict[int, int]:
        """Pursuer sysid -> local port of its own link (empty without ``api_base_port``)."""
        return {sid: link.local_address[1] for sid, link in self._api.items()}

    @property
    def api_target_ports(self) -> dict[int, int]:
        """Pursuer sysid -> the port its own link sends to (``api_base_port + i``)."""
        if self.api_base_port is None:
            return {}
        return {v.system_id: self.api_base_port + v.index for v in self.pursuers}

    def vehicle(self, system_id: int) -> SimVehicle:
        return self._by_id[system_id]

    def truth(self) -> TeamState:
        """The world's true state (batch of 1): what tests compare telemetry against."""
        return self.world.team_state()

    @property
    def outcome(self) -> Outcome:
        return Outcome(int(self.world.outcome[0]))

    @property
    def is_running(self) -> bool:
        """Entered and its loop alive (a loop that died on an error is not running)."""
        return self._task is not None and not self._task.done()

    @property
    def sim_time_s(self) -> float:
        """Simulated seconds since the mock started (HEARTBEAT time_boot_ms / 1000)."""
        return self.clock.now() - self._t0_s

    def link_counters(self) -> dict[str, LinkCounters]:
        out = {}
        if self._shared is not None:
            out["gcs"] = self._shared.counters
        for sid, link in self._api.items():
            out[f"api{sid}"] = link.counters
        return out

    def counters(self) -> dict[str, Any]:
        """Totals over every link and vehicle: bad input, handler errors, timing misses."""
        total = LinkCounters()
        for c in self.link_counters().values():
            total.add(c)
        out: dict[str, Any] = total.as_dict()
        out.update(vehicle_totals(self.vehicles))
        out.update(
            step_errors=self.step_errors,
            late_steps=self.late_steps,
            skipped_steps=self.skipped_steps,
            missed_stream_slots=self.missed_stream_slots,
            echo_dropped=self.echo_dropped,
            not_for_us=self.not_for_us,
        )
        # Per-verdict totals of the signature checks (None: signing off).
        out["signing"] = self.verifier.counters.as_dict() if self.verifier is not None else None
        out["faults"] = self.faults.counters.as_dict() if self.faults is not None else None
        return out

    def status(self) -> dict[str, Any]:
        """A compact live status (the ``swarmctl sitl`` status line)."""
        return {
            "sim_time_s": round(self.sim_time_s, 2),
            "world_time_s": round(float(self.world.t_s[0]), 2),
            "outcome": self.outcome.name,
            "pursuers": {
                v.system_id: f"{v.mode.name}{'' if v.armed else '/disarmed'}" for v in self.pursuers
            },
            "rx": sum(c.messages_rx for c in self.link_counters().values()),
            "tx": sum(c.datagrams_tx for c in self.link_counters().values()),
            "lag_s": round(max(0.0, self.clock.now() - self._next_step_s), 3),
        }

    @staticmethod
    def _require(link: UdpLink | None) -> UdpLink:
        if link is None:
            raise RuntimeError("MockSitl is not running: use it as `async with MockSitl(...)`")
        return link

    # ------------------------------------------------------------ lifecycle
    async def __aenter__(self) -> MockSitl:
        if self._entered:
            raise RuntimeError("MockSitl is not reentrant")
        self._entered = True
        try:
            verifier, faults = self.verifier, self.faults
            self._shared = await UdpLink.open(
                "gcs",
                (self._bind_host, self._gcs_bind_port),
                self.gcs,
                self._on_message,
                verifier=verifier,
                faults=faults,
            )
            self._link_vehicles[id(self._shared)] = dict(self._by_id)
            for v in [*self.pursuers, *(() if self.adsb else self.evaders)]:
                v.outputs.append(self._gated(v, self._shared.broadcast))
            if self.api_base_port is not None:
                for p in self.pursuers:
                    link = await UdpLink.open(
                        f"api{p.system_id}",
                        (self._bind_host, 0),
                        ("127.0.0.1", self.api_base_port + p.index),
                        self._on_message,
                        verifier=verifier,
                        faults=faults,
                    )
                    self._api[p.system_id] = link
                    self._link_vehicles[id(link)] = {p.system_id: p}
                    p.outputs.append(self._gated(p, link.broadcast))
        except OSError as exc:
            self._close_links()
            raise SitlConfigError("bind", (self._bind_host, self._gcs_bind_port), str(exc)) from exc
        tally = getattr(self.clock, "tally", None)
        if tally is not None:
            # The lockstep clock waits for every datagram between its endpoints.
            for link in [self._shared, *self._api.values()]:
                link.tally = tally
                tally.add_endpoint(link.local_address)
        self._t0_s = self.clock.now()
        for v in self.vehicles:
            v.t0_s = self._t0_s  # power-on: time_boot_ms and the EKF's boot count from here
        self._start_episode()
        self._task = asyncio.create_task(self._run(), name=f"mock-sitl-{self.scenario.name}")
        return self

    async def __aexit__(self, *exc_info: object) -> None:
        task, self._task = self._task, None
        if task is not None:
            task.cancel()
            # A loop that died on its own re-raises its error here.
            with contextlib.suppress(asyncio.CancelledError):
                await task
        self._close_links()

    def _close_links(self) -> None:
        for link in [self._shared, *self._api.values()]:
            if link is not None:
                link.close()

    @torch.inference_mode()
    def reset_episode(self) -> None:
        """A new deployment (next draw of the seeded world): every pursuer armed, holding
        (grounded: disarmed on the floor below it)."""
        self.world.reset()
        self._engaged = not self.start_on_engage
        self._start_episode()

    @torch.inference_mode()
    def _start_episode(self) -> None:
        now = self.clock.now()
        w = self.world
        self.deployment_enu_m = w.p_pos[0].clone()
        if self.grounded:
            w.p_pos[0, :, 2] = self.scenario.arena.alt_min_m
            w.p_vel[0].zero_()
        pos = w.p_pos[0].tolist()
        for p in self.pursuers:
            if self.grounded:
                p.ground(tuple(pos[p.index]), now)
                continue
            p.armed = True
            p.landed = False
            p.mode = self.profile.mode_named(self.profile.initial_mode)
            p.mode_entered_s = now
            p.target_enu_m = tuple(pos[p.index])
            p.setpoint_t_s = None
        self._prev_rpy = None
        self._snapshot()
        self._next_step_s = now + self.world.dt_s
        # Every stream starts now, on the world's step grid: a stream at the step rate is
        # sent right after each step, so one step's messages of all vehicles leave
        # together and a client never mixes two steps of the world in one picture.
        for v in self.vehicles:
            for s in v.streams.values():
                s.next_due_s = now

    # ------------------------------------------------------------ inbound
    def _on_message(self, link: UdpLink, msg: mavlink.MAVLink_message, addr: Address) -> None:
        if msg.get_srcSystem() in self._by_id:
            self.echo_dropped += 1  # our own traffic looped back: never act on it
            return
        vehicles = self._link_vehicles.get(id(link), {})
        target = getattr(msg, "target_system", 0)
        now = self.clock.now()
        if target == 0:
            chosen = list(vehicles.values())
        elif target in vehicles:
            chosen = [vehicles[target]]
        else:
            self.not_for_us += 1
            return
        faults = self.faults
        self._instant_s = now - self._t0_s
        for v in chosen:
            if faults is not None and faults.dead(v.system_id, self._instant_s):
                faults.counters.dead_rx += 1  # its radio is off: the message never arrives
                continue
            v.handle(msg, self._gated(v, v.replier(link.send_to, addr)), now)

    def _gated(self, v: SimVehicle, send: Callable[[T], None]) -> Callable[[T], None]:
        """A vehicle's output (to a link, or a reply), silent while its link is dead."""
        if self.faults is None:
            return send
        return self.faults.gated(v.system_id, send, lambda: self._instant_s)

    # ------------------------------------------------------------ the loop
    async def _run(self) -> None:
        clock = self.clock
        dt = self.world.dt_s
        while True:
            now = clock.now()
            # One world step per pass, then the telemetry that is due: when the machine
            # is slow, steps catch up over several passes instead of starving the streams.
            if self._next_step_s <= now:
                behind = int((now - self._next_step_s) / dt)
                if behind > MAX_CATCHUP_STEPS:
                    self.skipped_steps += behind
                    self._next_step_s += behind * dt
                elif behind >= 1:
                    self.late_steps += 1
                self._guarded_step()
                self._next_step_s += dt
            wake = self._next_step_s
            t = clock.now()
            boot_s = self._instant_s = t - self._t0_s
            factor = self.faults.rate_factor(boot_s) if self.faults is not None else 1.0
            # In lockstep (no faults: they lose and delay datagram by datagram) a
            # vehicle's messages of one pass leave in one datagram, as PX4 packs them.
            together = self._lockstep and self.faults is None and self.pack_datagrams
            for v in self.vehicles:
                due, missed = v.send_due(t, boot_s, factor, STREAM_CATCHUP_S, together)
                wake = min(wake, due)
                self.missed_stream_slots += missed
            if wake > clock.now():
                await clock.sleep_until(wake)
            else:
                await asyncio.sleep(0)  # behind schedule: still let datagrams and others run

    @torch.inference_mode()
    def _guarded_step(self) -> None:
        # The world lives in inference mode (creation, reset, step, snapshot): no autograd
        # bookkeeping, a fifth of a batch-1 step, the same bits. Poke it in that mode too.
        try:
            self._step()
        except Exception:
            self.step_errors += 1
            if self.step_errors == 1 or self.step_errors % 1000 == 0:
                log.exception("mock SITL world step failed (%d so far)", self.step_errors)

    def _step(self) -> None:
        self.steps_run += 1
        world = self.world
        now = self.clock.now()
        action = self._actions(now)
        if not self._engaged:
            if not any(k in ("attitude", "attitude_climb") for k in self._last_kinds):
                if self.grounded:
                    # Taking off and flying to the deployment: the pursuers fly, the
                    # world (evaders, episode time) waits.
                    self._free_flight(action.unsqueeze(0))
                    self.free_flight_steps += 1
                self._snapshot()
                return
            self._engaged = True
        if bool(world.running[0]):
            world.step(action.unsqueeze(0))
            self.sim_steps += 1
        elif self.keep_flying:
            self._free_flight(action.unsqueeze(0))
            self.free_flight_steps += 1
        self._snapshot()

    def _actions(self, now_s: float) -> torch.Tensor:
        """``(Np, 3)`` world actions from every pursuer's autopilot demand (``physics``)."""
        world = self.world
        demands = [p.demand(now_s) for p in self.pursuers]
        self._last_kinds = [d.kind for d in demands]
        p = world.p_pos[0], world.p_vel[0], world.p_yaw[0]
        action, yaw_sp = autopilot_actions(demands, *p, world.p_limits)
        if self.dynamics is not None:
            self.dynamics.yaw_sp_rad = yaw_sp.unsqueeze(0)
        return action

    def _free_flight(self, action: torch.Tensor) -> None:
        free_flight(
            self.world, action, (self.scenario.arena.alt_min_m, self.scenario.arena.alt_max_m)
        )

    def _snapshot(self) -> None:
        origin = self.scenario.origin
        vehicles = self.vehicles
        landed = lambda k, up_m, speed_m_s: vehicles[k].update_landed(up_m, speed_m_s)  # noqa: E731
        snaps, self._prev_rpy = world_snapshots(self.world, origin, self._prev_rpy, landed)
        faults = self.faults
        t_s = self.sim_time_s
        for v, snap in zip(vehicles, snaps, strict=True):
            v.snapshot = snap
            glitch = faults.glitch_enu_m(v.system_id, t_s) if faults is not None else None
            v.reported = None if glitch is None else shifted(snap, *glitch, origin)
