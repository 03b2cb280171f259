"""The pursuers' reward (paper §2.3.3), per agent, on its nearest active evader.

``r_i = r_track + r_dist + r_capture``:

- tracking (eq. 9, read as a closing-speed term): ``w_track (v_i - v_e) · los / v_max``,
  the rate at which pursuer i closes on its evader, normalised; positive when it closes,
  negative when it falls behind. The paper's ``V cos(...)`` of the relative heading
  angles is this product for the pursuer's own speed; using the relative velocity also
  rewards meeting the evader head-on instead of trailing it.
- multi-stage distance (eq. 10): ``R_far D_far / D`` for ``D_mid < D <= D_far``,
  ``R_mid D_mid / D`` for ``D_near < D <= D_mid``, ``R_near min(D_near / D, near_cap)``
  for ``D <= D_near``, zero beyond ``D_far``; ``R_near > R_mid > R_far`` and ``D_near``
  slightly above the capture radius. The cap keeps the ``1/D`` term finite at ``D = 0``.
- capture (eq. 11): ``+capture_reward`` to every active pursuer when an evader is
  captured (a capture needs several pursuers at once, so the team shares it), and
  ``escape_penalty`` (negative) to every pursuer when one escapes.
- time cost (not in the paper, off by default): ``-time_cost_per_s * dt`` to every
  active pursuer every step, so a longer discount horizon pays for a faster capture
  instead of for loitering near the evader.

Every constant is a per-step reward unless its name carries a unit.
"""

from __future__ import annotations

import math

import torch
from pydantic import BaseModel, ConfigDict, Field, model_validator

from swarmcore.scenario import Scenario
from swarmcore.world import StepResult, TeamState

__all__ = ["RewardConfig", "compute_reward", "distance_reward"]


class RewardConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    track_weight: float = Field(0.05, ge=0, description="tracking reward at closing speed v_max")
    d_far_m: float = Field(800.0, gt=0, description="distance reward starts inside this range")
    d_mid_m: float = Field(250.0, gt=0, description="mid stage (tracking) starts inside this")
    d_near_factor: float = Field(
        1.2, gt=1.0, description="D_near as a multiple of the capture radius"
    )
    r_far: float = Field(0.01, ge=0, description="far-stage reward scale per step")
    r_mid: float = Field(0.03, ge=0, description="mid-stage reward scale per step")
    r_near: float = Field(0.1, ge=0, description="near-stage reward scale per step")
    near_cap: float = Field(2.0, ge=1.0, description="largest D_near / D ratio rewarded")
    capture_reward: float = Field(10.0, ge=0, description="to each pursuer per captured evader")
    escape_penalty: float = Field(-10.0, le=0, description="to each pursuer per escaped evader")
    time_cost_per_s: float = Field(
        0.0, ge=0, description="reward taken from each active pursuer per second of pursuit"
    )

    @model_validator(mode="after")
    def _ordered(self) -> RewardConfig:
        if not self.d_mid_m < self.d_far_m:
            raise ValueError("d_mid_m must be below d_far_m")
        if not self.r_far < self.r_mid < self.r_near:
            raise ValueError("stage rewards must satisfy r_far < r_mid < r_near (paper eq. 10)")
        return self

    def d_near_m(self, scenario: Scenario) -> float:
        return self.d_near_factor * scenario.capture.radius_m


def distance_reward(d_m: torch.Tensor, cfg: RewardConfig, d_near_m: float) -> torch.Tensor:
    """Eq. 10 of the paper, elementwise on distances (infinite distance gives 0)."""
    safe = d_m.clamp_min(1e-6)
    far = cfg.r_far * cfg.d_far_m / safe
    mid = cfg.r_mid * cfg.d_mid_m / safe
    near = cfg.r_near * (d_near_m / safe).clamp_max(cfg.near_cap)
    out = torch.where(d_m <= cfg.d_far_m, far, torch.zeros_like(d_m))
    out = torch.where(d_m <= cfg.d_mid_m, mid, out)
    out = torch.where(d_m <= d_near_m, near, out)
    return torch.where(torch.isfinite(d_m), out, torch.zeros_like(d_m))


def compute_reward(
    before: TeamState, after: TeamState, step: StepResult, scenario: Scenario, cfg: RewardConfig
) -> torch.Tensor:
    """Per-pursuer rewards ``(B, Np)`` of one step from ``before`` to ``after``.

    The dense terms use the nearest evader still active *before* the step (the one the
    pursuer was chasing), at its position after the step.
    """
    rel = before.e_pos.unsqueeze(1) - before.p_pos.unsqueeze(2)  # (B, Np, Ne, 3)
    dist = rel.norm(dim=-1)
    dist = torch.where(before.e_active.unsqueeze(1), dist, torch.full_like(dist, math.inf))
    idx = dist.argmin(dim=-1)  # (B, Np)
    has_target = torch.isfinite(dist.min(dim=-1).values)
    g3 = idx.unsqueeze(-1).expand(-1, -1, 3)
    e_pos = torch.gather(after.e_pos, 1, g3)
    e_vel = torch.gather(after.e_vel, 1, g3)
    los = e_pos - after.p_pos
    d = los.norm(dim=-1)
    los_u = los / d.unsqueeze(-1).clamp_min(1e-6)
    closing = ((after.p_vel - e_vel) * los_u).sum(-1) / scenario.pursuer.v_max_m_s
    dense = cfg.track_weight * closing + distance_reward(d, cfg, cfg.d_near_m(scenario))
    dense = torch.where(has_target, dense, torch.zeros_like(dense))

    n_caught = step.captured_now.sum(dim=1).to(dense.dtype)  # (B,)
    n_escaped = step.escaped_now.sum(dim=1).to(dense.dtype)
    sparse = cfg.capture_reward * n_caught + cfg.escape_penalty * n_escaped
    reward = dense + sparse.unsqueeze(1) - cfg.time_cost_per_s * scenario.timing.dt_s
    return reward * before.p_active.to(dense.dtype)
