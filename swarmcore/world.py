"""The batched pursuit world: every state tensor has a leading batch dimension.

One ``BatchedWorld`` steps ``batch`` independent episodes of one scenario at once, with
its own ``torch.Generator`` (never the caller's global RNG), so a seed fixes every
deployment and every noise draw. Finished episodes can be reset in place
(``reset(mask)``) while the others go on, which is what a training env needs; evaluation
runs every episode from its own seed without resets, so every policy meets the same
deployments and the same noise.

Rules (DESIGN.md, "The world model"):
- capture: an evader is captured when at least ``capture.count`` active pursuers are
  within ``capture.radius_m`` of it at the same step; a captured evader stops playing;
- escape: an active evader beyond the arena radius has escaped, and the episode fails;
- success: every evader captured; timeout: ``max_time_s`` reached first. Capture time is
  the time of the last capture.

Options (all off by default; off, the world is bit for bit the calibrated one):
``randomization`` (``swarmcore.randomization``: per-episode pursuer dynamics, latency,
observation noise and stale telemetry; the policy reads ``observed_state()``) and
``team_loss`` (``swarmcore.team_loss``: pursuers that leave the team during an
episode). Their draws come from generators of their own, so the deployments and the
process noise of a seed are the same with and without them. A ``learned`` evader flies
``evader_policy``, a network called on the whole batch each step (``swarmcore.evader``:
``learned_evader``); it draws no random numbers.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import torch

from swarmcore.evader import EvaderNetwork, check_evader_policy, evader_actions, learned_evader
from swarmcore.kinematics import VehicleLimits, attitude_rpy, step_point_mass
from swarmcore.multirotor import AirframeConfig, Multirotor
from swarmcore.randomization import RandomizationConfig
from swarmcore.scenario import Scenario
from swarmcore.team_loss import TeamDropout, TeamLoss, check_team_loss

#: Offsets of the option generators' seeds from the world's seed.
_RZ_SEED, _LOSS_SEED = 0x5EED_0001, 0x5EED_0002

__all__ = ["DYNAMICS", "BatchedWorld", "Outcome", "StepResult", "TeamState", "judge", "limits_of"]

#: The pursuers' vehicle models (``BatchedWorld(dynamics=...)``).
DYNAMICS = ("pointmass", "multirotor")


class Outcome(enum.IntEnum):
    RUNNING = 0
    CAPTURED = 1
    ESCAPED = 2
    TIMEOUT = 3


@dataclass(frozen=True)
class TeamState:
    """What a pursuer policy may see, batched: the same structure in training and flight.

    The bridge builds it from telemetry; the world builds it from its own state.
    ``p_active`` masks pursuers that are flying with the team (a stale or released
    vehicle is not); ``e_active`` masks evaders still to be captured.
    """

    p_pos: torch.Tensor  # (B, Np, 3) ENU m
    p_vel: torch.Tensor  # (B, Np, 3) ENU m/s
    p_rpy: torch.Tensor  # (B, Np, 3) roll, pitch, yaw rad (ENU/FLU)
    p_active: torch.Tensor  # (B, Np) bool
    e_pos: torch.Tensor  # (B, Ne, 3)
    e_vel: torch.Tensor  # (B, Ne, 3)
    e_active: torch.Tensor  # (B, Ne) bool
    t_s: torch.Tensor  # (B,) episode time
    #: (B, Ne, 3) each evader's observed velocity averaged over time, or None: filled by
    #: the policy side (``policy.memory.VelocityMemory``) for an observation that
    #: reads it; neither the world nor the bridge computes it.
    e_vel_avg: torch.Tensor | None = None

    def rows(self, idx: torch.Tensor) -> TeamState:
        """The episodes ``idx`` ``(K,)`` of this batch, in that order (a copy)."""
        return self.map(lambda v: v.index_select(0, idx))

    def map(self, fn: Callable[[torch.Tensor], torch.Tensor]) -> TeamState:
        """``fn`` of every field that is set (``e_vel_avg`` may be None): ``map(Tensor.clone)``."""
        return TeamState(**{k: None if v is None else fn(v) for k, v in vars(self).items()})  # type: ignore[arg-type]


@dataclass(frozen=True)
class StepResult:
    """What one step changed, per episode ``(B,)`` or per evader ``(B, Ne)``."""

    outcome: torch.Tensor  # (B,) Outcome codes; RUNNING for episodes still going
    done: torch.Tensor  # (B,) episode ended at this step
    captured_now: torch.Tensor  # (B, Ne) evader captured at this step
    escaped_now: torch.Tensor  # (B, Ne) evader escaped at this step
    truncated: torch.Tensor  # (B,) ended by the time limit only


def limits_of(cfg: object) -> VehicleLimits:
    """The kinematic limits of a pursuer or evader config section."""
    return VehicleLimits(
        v_max_m_s=cfg.v_max_m_s,  # type: ignore[attr-defined]
        n_max=cfg.n_max,  # type: ignore[attr-defined]
        tilt_max_rad=math.radians(cfg.tilt_max_deg),  # type: ignore[attr-defined]
        attitude_tau_s=cfg.attitude_tau_s,  # type: ignore[attr-defined]
        accel_sigma_m_s2=cfg.accel_sigma_m_s2,  # type: ignore[attr-defined]
    )


def judge(
    scenario: Scenario,
    p_pos: torch.Tensor,
    p_active: torch.Tensor,
    e_pos: torch.Tensor,
    e_playing: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The capture and escape rules, once: ``(captured_now, escaped_now)``, ``(B, Ne)``.

    An evader still playing is captured when at least ``capture.count`` active pursuers
    are within ``capture.radius_m`` of it; one not captured and beyond the arena radius
    has escaped. The world judges its own state with it and the bridge judges telemetry.
    """
    dist = torch.linalg.vector_norm(e_pos.unsqueeze(2) - p_pos.unsqueeze(1), dim=-1)
    inside = (dist <= scenario.capture.radius_m) & p_active.unsqueeze(1)
    captured = e_playing & (inside.sum(dim=-1) >= scenario.capture.count)
    radial = torch.linalg.vector_norm(e_pos[..., :2], dim=-1)
    escaped = e_playing & ~captured & (radial > scenario.arena.radius_m)
    return captured, escaped


class BatchedWorld:
    """``batch`` episodes of one scenario, stepped together on ``device``."""

    def __init__(
        self,
        scenario: Scenario,
        batch: int,
        *,
        seed: int = 0,
        device: str | torch.device = "cpu",
        dtype: torch.dtype = torch.float32,
        copies: int = 1,
        randomization: RandomizationConfig | None = None,
        team_loss: TeamLoss | TeamDropout | None = None,
        dynamics: str = "pointmass",
        airframe: AirframeConfig | None = None,
        evader_policy: EvaderNetwork | None = None,
    ) -> None:
        """``copies > 1``: the batch is that many copies of ``batch // copies`` episodes,
        with the same deployments and the same noise stream in every copy (common random
        numbers, to compare several policies episode by episode); episode
        ``c * (batch // copies) + k`` of a copy ``c`` is episode ``k`` of a world of
        ``batch // copies`` with the same seed. ``randomization`` and ``team_loss``: see
        the module's docstring (copies share their draws too). ``dynamics``: the pursuers'
        model, ``"pointmass"`` (``kinematics.step_point_mass``) or ``"multirotor"``
        (:attr:`multirotor`, a :class:`~swarmcore.multirotor.Multirotor` of
        ``airframe``). ``evader_policy``: the network of a ``learned`` evader, which
        needs one (every other strategy refuses one)."""
        check_evader_policy(scenario, evader_policy)
        self.evader_policy = evader_policy
        if dynamics not in DYNAMICS:
            raise ValueError(f"dynamics must be one of {', '.join(DYNAMICS)}, got {dynamics!r}")
        if airframe is not None and dynamics != "multirotor":
            raise ValueError(f"an airframe is the multirotor's; dynamics is {dynamics!r}")
        if batch < 1:
            raise ValueError(f"batch must be at least 1, got {batch}")
        if copies < 1 or batch % copies:
            raise ValueError(f"copies ({copies}) must be at least 1 and divide batch ({batch})")
        self.copies = copies
        self.scenario = scenario
        self.batch = batch
        self.device = torch.device(device)
        self.dtype = dtype
        self.generator = torch.Generator(device=self.device)
        self.generator.manual_seed(seed)
        self.p_limits = limits_of(scenario.pursuer)
        self.e_limits = limits_of(scenario.evader)
        self.dt_s = scenario.timing.dt_s
        self.max_steps = scenario.timing.max_steps
        self._alt_band = (scenario.arena.alt_min_m, scenario.arena.alt_max_m)
        b, n_p, n_e = batch, scenario.n_pursuers, scenario.n_evaders
        z3: dict[str, Any] = dict(device=self.device, dtype=dtype)
        self.p_pos = torch.zeros(b, n_p, 3, **z3)
        self.p_vel = torch.zeros(b, n_p, 3, **z3)
        self.p_dir = torch.zeros(b, n_p, 3, **z3)
        self.p_yaw = torch.zeros(b, n_p, **z3)
        self.p_active = torch.ones(b, n_p, dtype=torch.bool, device=self.device)
        self.e_pos = torch.zeros(b, n_e, 3, **z3)
        self.e_vel = torch.zeros(b, n_e, 3, **z3)
        self.e_dir = torch.zeros(b, n_e, 3, **z3)
        self.e_yaw = torch.zeros(b, n_e, **z3)
        self.e_exit = torch.zeros(b, n_e, 3, **z3)
        self.e_phase = torch.zeros(b, n_e, **z3)
        self.e_active = torch.ones(b, n_e, dtype=torch.bool, device=self.device)
        self.e_captured_at_s = torch.full((b, n_e), math.nan, **z3)
        self.e_threat = torch.zeros(b, n_e, dtype=torch.long, device=self.device)
        self.e_home = torch.zeros(b, n_e, 3, **z3)
        self.step_count = torch.zeros(b, dtype=torch.long, device=self.device)
        self.outcome = torch.zeros(b, dtype=torch.long, device=self.device)
        self.randomization = randomization
        self.team_loss = team_loss
        self.dynamics = dynamics
        #: the pursuers' multirotor model (its body rates, motors, wind); None: point mass
        self.multirotor = (
            Multirotor((b, n_p), self.p_limits, airframe, dtype=dtype, device=self.device)
            if dynamics == "multirotor"
            else None
        )
        self.pursuer_step = self.multirotor.step if self.multirotor else step_point_mass
        if team_loss is not None:
            check_team_loss(team_loss, n_p, scenario.capture.count, scenario.name)
        #: (B, Np) time each pursuer leaves the team (inf: never).
        self.p_lost_at_s = torch.full((b, n_p), math.inf, **z3)
        self._loss_gen = self._option_generator(seed, _LOSS_SEED)
        self._rz_gen = self._option_generator(seed, _RZ_SEED)
        if randomization is not None:
            self.rz_v_max_m_s = torch.full((b, 1, 1), self.p_limits.v_max_m_s, **z3)
            # The lag in double precision (see step_point_mass).
            self.rz_tau_s = torch.full(
                (b, 1, 1), self.p_limits.attitude_tau_s, dtype=torch.float64, device=self.device
            )
            self.rz_thrust = torch.ones(b, 1, **z3)
            self.rz_delay = torch.zeros(b, dtype=torch.long, device=self.device)
            self.rz_pos_sigma = torch.zeros(b, 1, 1, **z3)
            self.rz_vel_sigma = torch.zeros(b, 1, 1, **z3)
            self.rz_drop = torch.zeros(b, 1, **z3)
            k = randomization.max_delay_steps(self.dt_s)
            self._cmd_hist = torch.zeros(k + 1, b, n_p, 3, **z3)
            self._observed: TeamState | None = None
        self.reset()

    # ------------------------------------------------------------------ sampling
    def _option_generator(self, seed: int, offset: int) -> torch.Generator:
        gen = torch.Generator(device=self.device)
        gen.manual_seed((seed + offset) % (2**63))
        return gen

    # Every draw is batch first; with copies, one copy's draw is repeated for the others.
    def _draw(
        self,
        fn: Callable[..., torch.Tensor],
        b: int,
        *shape: int,
        generator: torch.Generator | None = None,
    ) -> torch.Tensor:
        c = self.copies
        gen = self.generator if generator is None else generator
        x = fn(b // c, *shape, generator=gen, device=self.device, dtype=self.dtype)
        return x if c == 1 else x.repeat(c, *([1] * len(shape)))

    def _randn(self, b: int, *shape: int) -> torch.Tensor:
        return self._draw(torch.randn, b, *shape)

    def _rand(self, b: int, *shape: int) -> torch.Tensor:
        return self._draw(torch.rand, b, *shape)

    @property
    def t_s(self) -> torch.Tensor:
        return self.step_count.to(self.dtype) * self.dt_s

    def reset(self, mask: torch.Tensor | None = None) -> None:
        """Draw new deployments for the episodes in ``mask`` (all when None), in place.

        Random numbers are drawn for the whole batch every time, so the stream that an
        episode sees does not depend on which other episodes were reset with it.
        """
        sc = self.scenario
        dep = sc.deployment
        b, n_p, n_e = self.batch, sc.n_pursuers, sc.n_evaders
        if mask is None:
            mask = torch.ones(b, dtype=torch.bool, device=self.device)

        # Evaders: centroid uniform in a disc, spread on a small circle, exits on the rim.
        r = dep.evader_spawn_radius_m * torch.sqrt(self._rand(b))
        a = 2 * math.pi * self._rand(b)
        centroid = torch.stack((r * torch.cos(a), r * torch.sin(a)), dim=-1)  # (B, 2)
        exit_bearing = 2 * math.pi * self._rand(b)
        spread_phase = 2 * math.pi * self._rand(b)
        if n_e > 1:
            k = torch.arange(n_e, device=self.device, dtype=self.dtype)
            ang = spread_phase.unsqueeze(1) + 2 * math.pi * k / n_e
            offs = 0.5 * dep.evader_separation_m * torch.stack((torch.cos(ang), torch.sin(ang)), -1)
            exit_offs = math.radians(dep.exit_spread_deg) * (k / (n_e - 1) - 0.5)
        else:
            offs = torch.zeros(b, 1, 2, device=self.device, dtype=self.dtype)
            exit_offs = torch.zeros(1, device=self.device, dtype=self.dtype)
        e_xy = centroid.unsqueeze(1) + offs
        e_z = dep.evader_alt_m + dep.alt_jitter_m * self._randn(b, n_e)
        e_pos = torch.cat((e_xy, e_z.unsqueeze(-1)), dim=-1)
        bearing = exit_bearing.unsqueeze(1) + exit_offs
        e_exit = torch.stack(
            (sc.arena.radius_m * torch.cos(bearing), sc.arena.radius_m * torch.sin(bearing), e_z),
            dim=-1,
        )
        e_heading = e_exit - e_pos
        e_heading = e_heading / torch.linalg.vector_norm(e_heading, dim=-1, keepdim=True).clamp_min(
            1e-9
        )
        e_vel = sc.evader.cruise_speed_m_s * e_heading
        e_phase = 2 * math.pi * self._rand(b, n_e)

        # Pursuers: a fan about the evaders' path, or a polygon around them.
        j = torch.arange(n_p, device=self.device, dtype=self.dtype)
        if dep.kind == "fan":
            centre = exit_bearing + math.radians(dep.bearing_deg)
            frac = (j / (n_p - 1) - 0.5) if n_p > 1 else torch.zeros_like(j)
            ang = centre.unsqueeze(1) + math.radians(dep.spread_deg) * frac
        else:  # encircle
            rot = 2 * math.pi * self._rand(b)
            ang = rot.unsqueeze(1) + 2 * math.pi * j / n_p
        p_xy = centroid.unsqueeze(1) + dep.range_m * torch.stack(
            (torch.cos(ang), torch.sin(ang)), -1
        )
        p_xy = p_xy + dep.position_jitter_m * self._randn(b, n_p, 2)
        # Keep every pursuer inside the arena (a deployment on the rim would be outside it).
        rad = torch.linalg.vector_norm(p_xy, dim=-1, keepdim=True)
        p_xy = p_xy * ((0.95 * sc.arena.radius_m) / rad.clamp_min(0.95 * sc.arena.radius_m))
        p_z = dep.pursuer_alt_m + dep.alt_jitter_m * self._randn(b, n_p)
        p_pos = torch.cat((p_xy, p_z.unsqueeze(-1)), dim=-1)
        to_evader = centroid.unsqueeze(1) - p_xy
        p_yaw = torch.atan2(to_evader[..., 1], to_evader[..., 0])
        lo, hi = self._alt_band
        p_pos[..., 2].clamp_(lo, hi)
        e_pos[..., 2].clamp_(lo, hi)
        e_exit[..., 2].clamp_(lo, hi)

        up = torch.zeros(b, 1, 3, device=self.device, dtype=self.dtype)
        up[..., 2] = 1.0
        m2, m3 = mask.view(b, 1), mask.view(b, 1, 1)
        self.p_pos = torch.where(m3, p_pos, self.p_pos)
        self.p_vel = torch.where(m3, torch.zeros_like(self.p_vel), self.p_vel)
        self.p_dir = torch.where(m3, up.expand(b, n_p, 3), self.p_dir)
        self.p_yaw = torch.where(m2, p_yaw, self.p_yaw)
        if self.multirotor is not None:
            self.multirotor.reset(mask)
        self.p_active = torch.where(m2, True, self.p_active)
        self.e_pos = torch.where(m3, e_pos, self.e_pos)
        self.e_vel = torch.where(m3, e_vel, self.e_vel)
        self.e_dir = torch.where(m3, up.expand(b, n_e, 3), self.e_dir)
        self.e_yaw = torch.where(m2, torch.atan2(e_heading[..., 1], e_heading[..., 0]), self.e_yaw)
        self.e_exit = torch.where(m3, e_exit, self.e_exit)
        self.e_phase = torch.where(m2, e_phase, self.e_phase)
        self.e_active = torch.where(m2, True, self.e_active)
        self.e_captured_at_s = torch.where(m2, math.nan, self.e_captured_at_s)
        self.e_threat = torch.where(m2, 0, self.e_threat)
        self.e_home = torch.where(m3, e_pos, self.e_home)
        self.step_count = torch.where(mask, 0, self.step_count)
        self.outcome = torch.where(mask, int(Outcome.RUNNING), self.outcome)
        if self.team_loss is not None:
            self._draw_team_loss(mask)
            self._apply_team_loss()
        if self.randomization is not None:
            self._draw_randomization(mask)
            self._observe(mask)

    def _draw_team_loss(self, mask: torch.Tensor) -> None:
        """Per episode, when each pursuer leaves (inf: never), for the episodes in mask."""
        loss, b, n_p = self.team_loss, self.batch, self.scenario.n_pursuers
        g = self._loss_gen
        # A random order of the pursuers per episode: the first k of it leave.
        rank = self._draw(torch.rand, b, n_p, generator=g).argsort(dim=1).argsort(dim=1)
        if isinstance(loss, TeamLoss):
            if loss.pursuers is not None:
                out = torch.zeros(b, n_p, dtype=torch.bool, device=self.device)
                out[:, list(loss.pursuers)] = True
            else:
                out = rank < loss.count
            at = torch.where(out, loss.at_s, math.inf)
        else:
            assert loss is not None
            hit = self._draw(torch.rand, b, generator=g) < loss.prob
            k = 1 + (self._draw(torch.rand, b, generator=g) * loss.max_count).long()
            k = k.clamp_max(loss.max_count)
            lo, hi = loss.at_s
            t = lo + (hi - lo) * self._draw(torch.rand, b, n_p, generator=g)
            out = hit.unsqueeze(1) & (rank < k.unsqueeze(1))
            at = torch.where(out, t, math.inf)
        self.p_lost_at_s = torch.where(mask.view(b, 1), at, self.p_lost_at_s)

    def _apply_team_loss(self) -> None:
        self.p_active = self.p_active & (self.t_s.view(-1, 1) < self.p_lost_at_s)

    def _draw_randomization(self, mask: torch.Tensor) -> None:
        rz, b, g = self.randomization, self.batch, self._rz_gen
        assert rz is not None

        def uni(rng: tuple[float, float], *shape: int) -> torch.Tensor:
            return rng[0] + (rng[1] - rng[0]) * self._draw(torch.rand, b, *shape, generator=g)

        m1, m2, m3 = mask.view(b, 1), mask.view(b, 1, 1), mask
        lim = self.p_limits
        self.rz_v_max_m_s = torch.where(
            m2, lim.v_max_m_s * uni(rz.v_max_scale, 1, 1), self.rz_v_max_m_s
        )
        self.rz_tau_s = torch.where(
            m2, lim.attitude_tau_s * uni(rz.attitude_tau_scale, 1, 1).double(), self.rz_tau_s
        )
        self.rz_thrust = torch.where(m1, uni(rz.thrust_scale, 1), self.rz_thrust)
        delay = torch.round(uni(rz.latency_s) / self.dt_s).long()
        self.rz_delay = torch.where(m3, delay.clamp(0, self._cmd_hist.shape[0] - 1), self.rz_delay)
        self.rz_pos_sigma = torch.where(m2, uni(rz.obs_pos_sigma_m, 1, 1), self.rz_pos_sigma)
        self.rz_vel_sigma = torch.where(m2, uni(rz.obs_vel_sigma_m_s, 1, 1), self.rz_vel_sigma)
        self.rz_drop = torch.where(m1, uni(rz.dropout_prob, 1), self.rz_drop)
        # Commands in flight at the start: hover (level, heading kept, one g).
        hover = torch.stack(
            (torch.full_like(self.p_yaw, math.pi / 2), self.p_yaw, torch.ones_like(self.p_yaw)),
            dim=-1,
        )
        self._cmd_hist = torch.where(m2.unsqueeze(0), hover.unsqueeze(0), self._cmd_hist)

    def _observe(self, refresh_all: torch.Tensor | None) -> None:
        """What the policy sees under randomisation: noisy, and stale where telemetry
        dropped out (``refresh_all``: episodes whose every vehicle is observed afresh)."""
        b, g = self.batch, self._rz_gen
        true = self.team_state()
        n_p, n_e = self.scenario.n_pursuers, self.scenario.n_evaders
        noise = self._draw(torch.randn, b, n_p + n_e, 6, generator=g)
        fresh = self._draw(torch.rand, b, n_p + n_e, generator=g) >= self.rz_drop
        if refresh_all is not None:
            fresh = fresh | refresh_all.view(b, 1)
        pos = torch.cat((true.p_pos, true.e_pos), 1) + self.rz_pos_sigma * noise[..., :3]
        vel = torch.cat((true.p_vel, true.e_vel), 1) + self.rz_vel_sigma * noise[..., 3:]
        rpy = true.p_rpy
        old = self._observed
        if old is not None:
            f3 = fresh.unsqueeze(-1)
            pos = torch.where(f3, pos, torch.cat((old.p_pos, old.e_pos), 1))
            vel = torch.where(f3, vel, torch.cat((old.p_vel, old.e_vel), 1))
            rpy = torch.where(f3[:, :n_p], rpy, old.p_rpy)
        self._observed = TeamState(
            p_pos=pos[:, :n_p],
            p_vel=vel[:, :n_p],
            p_rpy=rpy,
            p_active=true.p_active,
            e_pos=pos[:, n_p:],
            e_vel=vel[:, n_p:],
            e_active=true.e_active,
            t_s=true.t_s,
        )

    # ------------------------------------------------------------------ views
    def team_state(self) -> TeamState:
        return TeamState(
            p_pos=self.p_pos,
            p_vel=self.p_vel,
            p_rpy=attitude_rpy(self.p_dir, self.p_yaw),
            p_active=self.p_active,
            e_pos=self.e_pos,
            e_vel=self.e_vel,
            e_active=self.e_active,
            t_s=self.t_s,
        )

    def observed_state(self) -> TeamState:
        """What a pursuer policy sees: the true state, or under randomisation the noisy,
        possibly stale one of this step (drawn once per step)."""
        if self.randomization is None:
            return self.team_state()
        assert self._observed is not None
        obs = self._observed
        # Membership is never stale (a caller may have taken a pursuer out since the draw).
        return TeamState(
            p_pos=obs.p_pos,
            p_vel=obs.p_vel,
            p_rpy=obs.p_rpy,
            p_active=self.p_active,
            e_pos=obs.e_pos,
            e_vel=obs.e_vel,
            e_active=self.e_active,
            t_s=obs.t_s,
        )

    @property
    def running(self) -> torch.Tensor:
        return self.outcome == int(Outcome.RUNNING)

    def capture_time_s(self) -> torch.Tensor:
        """``(B,)`` time of the last capture (NaN unless every evader was captured)."""
        t = self.e_captured_at_s.max(dim=1).values
        return torch.where(self.outcome == int(Outcome.CAPTURED), t, math.nan)

    # ------------------------------------------------------------------ stepping
    def step(self, p_action: torch.Tensor) -> StepResult:
        """Advance every running episode by ``dt_s`` under the pursuers' ``(B, Np, 3)`` actions.

        Episodes that have ended stay frozen (their state does not change) until reset,
        but random numbers are drawn for them too, so every episode's noise stream is
        fixed by the seed alone.
        """
        sc = self.scenario
        expected = (self.batch, sc.n_pursuers, 3)
        if tuple(p_action.shape) != expected:
            raise ValueError(
                f"pursuer actions must have shape {expected}, got {tuple(p_action.shape)}"
            )
        run = self.running
        t = self.t_s
        if self.evader_policy is None:
            e_action, threat = evader_actions(
                *(sc.evader, self.e_limits, self.e_pos, self.e_vel, self.e_exit, self.e_phase),
                *(self.p_pos, self.p_active, t, self.e_home),
            )
        else:
            e_action, threat = learned_evader(
                *(sc, self.e_limits, self.evader_policy, self.e_pos, self.e_vel, self.e_exit),
                *(self.p_pos, self.p_vel, self.p_active, t),
            )
        p_noise = self._randn(*self.p_vel.shape)
        e_noise = self._randn(*self.e_vel.shape)
        p_action = torch.nan_to_num(p_action.to(self.dtype), nan=0.0)
        rz_kw: dict[str, torch.Tensor] = {}
        if self.randomization is not None:
            # Commands in flight: the one applied now was given rz_delay steps ago.
            self._cmd_hist = torch.cat((p_action.unsqueeze(0), self._cmd_hist[:-1]))
            idx = torch.arange(self.batch, device=self.device)
            p_action = self._cmd_hist[self.rz_delay, idx].clone()
            n_max = self.p_limits.n_max
            p_action[..., 2] = (p_action[..., 2].clamp(0.0, n_max) * self.rz_thrust).clamp_max(
                n_max
            )
            rz_kw = {"v_max_m_s": self.rz_v_max_m_s, "attitude_tau_s": self.rz_tau_s}
        p_new = self.pursuer_step(
            self.p_pos,
            self.p_vel,
            self.p_dir,
            self.p_yaw,
            p_action,
            self.p_limits,
            self.dt_s,
            self._alt_band,
            p_noise,
            **rz_kw,
        )
        e_new = step_point_mass(
            self.e_pos,
            self.e_vel,
            self.e_dir,
            self.e_yaw,
            e_action,
            self.e_limits,
            self.dt_s,
            self._alt_band,
            e_noise,
        )
        # Pursuers of ended episodes and inactive pursuers freeze; so do captured evaders.
        p_move = run.view(-1, 1) & self.p_active
        e_move = run.view(-1, 1) & self.e_active
        self.p_pos = torch.where(p_move.unsqueeze(-1), p_new[0], self.p_pos)
        self.p_vel = torch.where(p_move.unsqueeze(-1), p_new[1], self.p_vel)
        self.p_dir = torch.where(p_move.unsqueeze(-1), p_new[2], self.p_dir)
        self.p_yaw = torch.where(p_move, p_new[3], self.p_yaw)
        self.e_pos = torch.where(e_move.unsqueeze(-1), e_new[0], self.e_pos)
        self.e_vel = torch.where(
            e_move.unsqueeze(-1),
            e_new[1],
            torch.where(self.e_active.unsqueeze(-1), self.e_vel, torch.zeros_like(self.e_vel)),
        )
        self.e_dir = torch.where(e_move.unsqueeze(-1), e_new[2], self.e_dir)
        self.e_yaw = torch.where(e_move, e_new[3], self.e_yaw)
        self.e_threat = torch.where(e_move, threat, self.e_threat)
        self.step_count = torch.where(run, self.step_count + 1, self.step_count)
        result = self._judge(run)
        if self.team_loss is not None:
            self._apply_team_loss()
        if self.randomization is not None:
            self._observe(None)
        return result

    def _judge(self, run: torch.Tensor) -> StepResult:
        sc = self.scenario
        playing = self.e_active & run.view(-1, 1)
        captured_now, escaped_now = judge(sc, self.p_pos, self.p_active, self.e_pos, playing)
        t_now = self.t_s
        self.e_captured_at_s = torch.where(
            captured_now, t_now.view(-1, 1).expand_as(self.e_captured_at_s), self.e_captured_at_s
        )
        self.e_active = self.e_active & ~captured_now
        all_captured = run & ~self.e_active.any(dim=1)
        any_escaped = run & escaped_now.any(dim=1)
        timed_out = run & ~all_captured & ~any_escaped & (self.step_count >= self.max_steps)
        outcome = torch.where(
            any_escaped,
            int(Outcome.ESCAPED),
            torch.where(
                all_captured, int(Outcome.CAPTURED), torch.where(timed_out, int(Outcome.TIMEOUT), 0)
            ),
        )
        self.outcome = torch.where(run, outcome, self.outcome)
        done = run & (outcome != int(Outcome.RUNNING))
        return StepResult(
            outcome=torch.where(run, outcome, 0),
            done=done,
            captured_now=captured_now,
            escaped_now=escaped_now,
            truncated=timed_out,
        )
