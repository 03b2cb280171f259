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
"""

from __future__ import annotations

import enum
import math
from collections.abc import Callable
from dataclasses import dataclass

import torch

from swarmcore.evader import evader_actions
from swarmcore.kinematics import VehicleLimits, attitude_rpy, step_point_mass
from swarmcore.scenario import Scenario

__all__ = ["BatchedWorld", "Outcome", "StepResult", "TeamState", "judge", "limits_of"]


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
    ) -> None:
        """``copies > 1``: the batch is that many copies of ``batch // copies`` episodes,
        with the same deployments and the same noise stream in every copy (common random
        numbers, to compare several policies episode by episode); episode
        ``c * (batch // copies) + k`` of a copy ``c`` is episode ``k`` of a world of
        ``batch // copies`` with the same seed."""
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
        z3 = dict(device=self.device, dtype=dtype)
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
        self.step_count = torch.zeros(b, dtype=torch.long, device=self.device)
        self.outcome = torch.zeros(b, dtype=torch.long, device=self.device)
        self.reset()

    # ------------------------------------------------------------------ sampling
    # Every draw is batch first; with copies, one copy's draw is repeated for the others.
    def _draw(self, fn: Callable[..., torch.Tensor], b: int, *shape: int) -> torch.Tensor:
        c = self.copies
        x = fn(b // c, *shape, generator=self.generator, device=self.device, dtype=self.dtype)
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
        self.step_count = torch.where(mask, 0, self.step_count)
        self.outcome = torch.where(mask, int(Outcome.RUNNING), self.outcome)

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
        e_action, threat = evader_actions(
            sc.evader,
            self.e_limits,
            self.e_pos,
            self.e_vel,
            self.e_exit,
            self.e_phase,
            self.p_pos,
            self.p_active,
            t,
        )
        p_noise = self._randn(*self.p_vel.shape)
        e_noise = self._randn(*self.e_vel.shape)
        p_action = torch.nan_to_num(p_action.to(self.dtype), nan=0.0)
        p_new = step_point_mass(
            self.p_pos,
            self.p_vel,
            self.p_dir,
            self.p_yaw,
            p_action,
            self.p_limits,
            self.dt_s,
            self._alt_band,
            p_noise,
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
        return self._judge(run)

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
