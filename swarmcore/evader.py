"""The evader library: the threat-based strategy (paper §4.1, Table 1; decided in
DESIGN.md) and scripted alternatives, chosen by the scenario's ``evader.strategy`` (or
``with_evader``).

- ``threat`` (the calibrated default, below);
- ``straight``: a fixed course at cruise speed toward its exit, whatever the pursuers
  do, then a hover at the exit (held ``HOVER_MARGIN_M`` inside the rim, so it never
  escapes: the pursuers must still catch it);
- ``hover``: holds its spawn point (it brakes from its cruise start and flies back);
- ``zigzag``: full speed along legs ``zigzag_angle_deg`` either side of the course to
  its exit, switching every ``zigzag_period_s`` (de-synchronised per evader); it ignores
  the pursuers.

Threat-based: each evader rates its threat by the distance ``d`` to the nearest pursuer:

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
from swarmcore.scenario import EVADER_STRATEGIES, EvaderConfig, Scenario

__all__ = [
    "EVADER_STRATEGIES",
    "HOVER_MARGIN_M",
    "THREAT_HIGH",
    "THREAT_LOW",
    "THREAT_MEDIUM",
    "evader_actions",
    "with_evader",
]

THREAT_LOW, THREAT_MEDIUM, THREAT_HIGH = 0, 1, 2

#: ``straight``: the hover point lies this far inside the rim, on the course to the exit.
HOVER_MARGIN_M = 10.0
#: Position-hold gain of ``straight`` and ``hover`` [1/s]: the desired velocity is this
#: times the distance to the point, capped at the strategy's speed (no overshoot).
HOLD_GAIN_1_S = 0.3


def with_evader(scenario: Scenario, strategy: str) -> Scenario:
    """``scenario`` with its evaders flying ``strategy`` (validated; the rest unchanged)."""
    if strategy not in EVADER_STRATEGIES:
        raise ValueError(
            f"unknown evader {strategy!r}: expected one of {', '.join(EVADER_STRATEGIES)}"
        )
    if scenario.evader.strategy == strategy:
        return scenario
    data = scenario.model_dump()
    data["evader"]["strategy"] = strategy
    return Scenario.model_validate(data)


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
    e_home: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Actions ``(B, Ne, 3)`` and threat levels ``(B, Ne)`` of every evader.

    ``p_active`` ``(B, Np)`` masks pursuers that count (a lost pursuer is not a threat);
    ``e_phase`` ``(B, Ne)`` de-synchronises the jinks; ``t_s`` ``(B,)`` is episode time;
    ``e_home`` ``(B, Ne, 3)`` is each evader's spawn point (``hover`` holds it). The
    threat level is computed for every strategy (the scripted ones ignore it).
    """
    if cfg.strategy == "threat":
        return _threat(cfg, limits, e_pos, e_vel, e_exit, e_phase, p_pos, p_active, t_s)
    threat = _threat_level(cfg, e_pos, p_pos, p_active)
    if cfg.strategy == "zigzag":
        course = e_exit - e_pos
        base = torch.atan2(course[..., 1], course[..., 0])
        leg = torch.sign(torch.sin(math.pi * t_s.unsqueeze(-1) / cfg.zigzag_period_s + e_phase))
        leg = torch.where(leg == 0, torch.ones_like(leg), leg)
        head = base + leg * math.radians(cfg.zigzag_angle_deg)
        direction = torch.stack((torch.cos(head), torch.sin(head), torch.zeros_like(head)), -1)
        # Hold the start altitude of the exit point (the exit carries it).
        direction[..., 2] = (HOLD_GAIN_1_S * course[..., 2] / cfg.v_max_m_s).clamp(-0.5, 0.5)
        vel_des = cfg.v_max_m_s * direction
    else:
        if cfg.strategy == "straight":
            rim = torch.linalg.vector_norm(e_exit[..., :2], dim=-1, keepdim=True).clamp_min(1e-9)
            target = e_exit.clone()
            target[..., :2] = e_exit[..., :2] * ((rim - HOVER_MARGIN_M).clamp_min(0.0) / rim)
        else:  # hover
            if e_home is None:
                raise ValueError("the hover evader needs e_home (its spawn points)")
            target = e_home
        err = target - e_pos
        dist = torch.linalg.vector_norm(err, dim=-1, keepdim=True)
        speed = (HOLD_GAIN_1_S * dist).clamp_max(cfg.cruise_speed_m_s)
        vel_des = _unit(err) * speed
    action = velocity_to_action(e_vel, vel_des, cfg.velocity_gain_1_s, limits)
    return action, threat


def _threat_level(
    cfg: EvaderConfig, e_pos: torch.Tensor, p_pos: torch.Tensor, p_active: torch.Tensor
) -> torch.Tensor:
    dist = torch.linalg.vector_norm(e_pos.unsqueeze(2) - p_pos.unsqueeze(1), dim=-1)
    dist = torch.where(p_active.unsqueeze(1), dist, torch.full_like(dist, math.inf))
    d1 = dist.min(dim=-1).values
    return torch.where(
        d1 <= cfg.threat_high_m,
        THREAT_HIGH,
        torch.where(d1 <= cfg.threat_medium_m, THREAT_MEDIUM, THREAT_LOW),
    )


def _threat(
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
    """The threat-based strategy (the calibrated default; unchanged since calibration)."""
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
