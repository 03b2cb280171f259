"""The evaders' threat-based strategy (paper §4.1, Table 1; decided in DESIGN.md).

Each evader rates its threat by the distance ``d`` to the nearest pursuer:

- low (``d > threat_medium_m``): cruise toward its chosen exit at cruise speed;
- medium (``threat_high_m < d <= threat_medium_m``): full speed away from the
  distance-weighted centroid of the pursuers, bent toward its exit by ``exit_bias``;
- high (``d <= threat_high_m``): a maximum-overload break turn across the line of
  sight, to the side away from the second-nearest pursuer, with a vertical jink.

Every choice is a batched tensor expression: no Python branch per evader.
"""

from __future__ import annotations

import math

import torch

from swarmcore.kinematics import VehicleLimits, velocity_to_action
from swarmcore.scenario import EvaderConfig

__all__ = ["THREAT_HIGH", "THREAT_LOW", "THREAT_MEDIUM", "evader_actions"]

THREAT_LOW, THREAT_MEDIUM, THREAT_HIGH = 0, 1, 2


def _unit(v: torch.Tensor) -> torch.Tensor:
    return v / torch.linalg.vector_norm(v, dim=-1, keepdim=True).clamp_min(1e-9)


def evader_actions(
    cfg: EvaderConfig,
    limits: VehicleLimits,
    e_pos: torch.Tensor,
    e_vel: torch.Tensor,
    e_exit: torch.Tensor,
    e_phase: torch.Tensor,
    p_pos: torch.Tensor,
    p_active: torch.Tensor,
    t_s: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Actions ``(B, Ne, 3)`` and threat levels ``(B, Ne)`` of every evader.

    ``p_active`` ``(B, Np)`` masks pursuers that count (a lost pursuer is not a threat);
    ``e_phase`` ``(B, Ne)`` de-synchronises the jinks; ``t_s`` ``(B,)`` is episode time.
    """
    rel = e_pos.unsqueeze(2) - p_pos.unsqueeze(1)  # (B, Ne, Np, 3): pursuer -> evader
    dist = torch.linalg.vector_norm(rel, dim=-1)
    dist = torch.where(p_active.unsqueeze(1), dist, torch.full_like(dist, math.inf))
    n_p = p_pos.shape[1]
    k = min(2, n_p)
    near_d, near_i = torch.topk(dist, k, dim=-1, largest=False)
    d1 = near_d[..., 0]

    to_exit = _unit(e_exit - e_pos)

    # Medium: away from the distance-weighted pursuer centroid, bent toward the exit.
    weights = torch.where(torch.isfinite(dist), 1.0 / dist.clamp_min(1.0), torch.zeros_like(dist))
    away = (weights.unsqueeze(-1) * _unit(rel)).sum(dim=2)
    flee = _unit(_unit(away) + cfg.exit_bias * to_exit)

    # High: break across the line of sight of the nearest pursuer.
    idx1 = near_i[..., 0:1].unsqueeze(-1).expand(-1, -1, -1, 3)
    los = _unit(torch.gather(rel, 2, idx1).squeeze(2))  # nearest pursuer -> evader
    z_axis = torch.zeros_like(los)
    z_axis[..., 2] = 1.0
    perp = _unit(torch.linalg.cross(z_axis, los, dim=-1))
    if k > 1:
        idx2 = near_i[..., 1:2].unsqueeze(-1).expand(-1, -1, -1, 3)
        second = -torch.gather(rel, 2, idx2).squeeze(2)  # evader -> second pursuer
        second_finite = torch.isfinite(near_d[..., 1]).unsqueeze(-1)
        side_ref = torch.where(second_finite, -second, to_exit)
    else:
        side_ref = to_exit
    side = torch.where((perp * side_ref).sum(-1, keepdim=True) >= 0, 1.0, -1.0)
    brk = math.radians(cfg.break_away_deg)
    brk_dir = math.cos(brk) * side * perp + math.sin(brk) * los
    jink = torch.sign(torch.sin(2 * math.pi * t_s.unsqueeze(-1) / cfg.jink_period_s + e_phase))
    brk_dir = brk_dir.clone()
    brk_dir[..., 2] = brk_dir[..., 2] + cfg.jink_amplitude * jink
    brk_dir = _unit(brk_dir)

    threat = torch.where(
        d1 <= cfg.threat_high_m,
        THREAT_HIGH,
        torch.where(d1 <= cfg.threat_medium_m, THREAT_MEDIUM, THREAT_LOW),
    )
    t3 = threat.unsqueeze(-1)
    direction = torch.where(
        t3 == THREAT_HIGH, brk_dir, torch.where(t3 == THREAT_MEDIUM, flee, to_exit)
    )
    speed = torch.where(t3 == THREAT_LOW, cfg.cruise_speed_m_s, cfg.v_max_m_s)
    # At high threat the loop gain is multiplied so the break turn saturates the overload.
    gain = torch.where(t3 == THREAT_HIGH, 4.0 * cfg.velocity_gain_1_s, cfg.velocity_gain_1_s)
    action = velocity_to_action(e_vel, direction * speed, gain, limits)
    return action, threat
