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
  the pursuers;
- ``learned``: a trained network (``policy.evader_net``) maps :func:`evader_observation`
  to :func:`learned_actions`; the world evaluates it batched over its episodes
  (``BatchedWorld(evader_policy=...)``), under the same vehicle limits as the scripted
  evaders: a velocity command of at most the scenario's ``evader.v_max_m_s``, flown by the
  same velocity loop and point mass (which caps the speed at ``v_max_m_s`` and holds the
  altitude band).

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
from collections.abc import Callable

import torch

from swarmcore.kinematics import VehicleLimits, velocity_to_action
from swarmcore.scenario import EVADER_STRATEGIES, EVADERS, LEARNED_EVADER, EvaderConfig, Scenario

__all__ = [
    "EVADERS",
    "EVADER_ACTION_SIZE",
    "EVADER_OBS_FEATURES",
    "EVADER_OBS_LAYOUT",
    "EVADER_OBS_PURSUERS",
    "EVADER_STRATEGIES",
    "HOVER_MARGIN_M",
    "LEARNED_EVADER",
    "THREAT_HIGH",
    "THREAT_LOW",
    "THREAT_MEDIUM",
    "EvaderNetwork",
    "check_evader_policy",
    "evader_actions",
    "evader_observation",
    "learned_actions",
    "learned_evader",
    "threat_level",
    "with_dash",
    "with_evader",
]

THREAT_LOW, THREAT_MEDIUM, THREAT_HIGH = 0, 1, 2

#: ``straight``: the hover point lies this far inside the rim, on the course to the exit.
HOVER_MARGIN_M = 10.0
#: Position-hold gain of ``straight`` and ``hover`` [1/s]: the desired velocity is this
#: times the distance to the point, capped at the strategy's speed (no overshoot).
HOLD_GAIN_1_S = 0.3


#: The learned evader's observation layout (:func:`evader_observation`); its checkpoint
#: records it, and a checkpoint of another layout is refused.
EVADER_OBS_LAYOUT = "evader-obs-v1"
#: Pursuer slots in the observation: the nearest active ones (fewer: the rest are empty).
EVADER_OBS_PURSUERS = 4
_OWN_FEATURES, _SLOT_FEATURES = 8, 8
EVADER_OBS_FEATURES = _OWN_FEATURES + _SLOT_FEATURES * EVADER_OBS_PURSUERS
#: A network's output per evader: a velocity command (3) and a loop-gain setting (1).
EVADER_ACTION_SIZE = 4
#: The largest loop-gain multiple a learned evader may set (the threat evader's break turn).
_MAX_GAIN_SCALE = 4.0

#: A learned evader's network: ``(B, Ne, EVADER_OBS_FEATURES)`` observations ->
#: ``(B, Ne, EVADER_ACTION_SIZE)`` outputs in ``[-1, 1]`` (:func:`learned_actions`).
EvaderNetwork = Callable[[torch.Tensor], torch.Tensor]


def with_evader(scenario: Scenario, strategy: str) -> Scenario:
    """``scenario`` with its evaders flying ``strategy`` (validated; the rest unchanged)."""
    if strategy not in EVADERS:
        raise ValueError(f"unknown evader {strategy!r}: expected one of {', '.join(EVADERS)}")
    if scenario.evader.strategy == strategy:
        return scenario
    data = scenario.model_dump()
    data["evader"]["strategy"] = strategy
    return Scenario.model_validate(data)


def with_dash(scenario: Scenario) -> Scenario:
    """``scenario`` with evaders that fly full speed straight to their exits: the zigzag
    evader at 0 degrees, the simplest strategy a learned evader can find (the results'
    reference for it)."""
    data = with_evader(scenario, "zigzag").model_dump()
    data["evader"]["zigzag_angle_deg"] = 0.0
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
    if cfg.strategy == LEARNED_EVADER:
        raise ValueError(
            "the learned evader's actions come from its network: build the world with "
            "BatchedWorld(evader_policy=...) (policy.evader_net.load_evader)"
        )
    if cfg.strategy == "threat":
        return _threat(cfg, limits, e_pos, e_vel, e_exit, e_phase, p_pos, p_active, t_s)
    threat = threat_level(cfg, e_pos, p_pos, p_active)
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


def _exit_frame(e_exit: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``(cos, sin)`` ``(B, Ne)`` of each evader's exit bearing (its frame's yaw)."""
    psi = torch.atan2(e_exit[..., 1], e_exit[..., 0])
    return torch.cos(psi), torch.sin(psi)


def _to_frame(v: torch.Tensor, c: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
    """ENU vectors ``(..., 3)`` into the exit frame (``c``, ``s`` broadcast over ``...``)."""
    x, y = v[..., 0], v[..., 1]
    return torch.stack((c * x + s * y, -s * x + c * y, v[..., 2]), dim=-1)


def evader_observation(
    scenario: Scenario,
    e_pos: torch.Tensor,
    e_vel: torch.Tensor,
    e_exit: torch.Tensor,
    p_pos: torch.Tensor,
    p_vel: torch.Tensor,
    p_active: torch.Tensor,
    t_s: torch.Tensor,
) -> torch.Tensor:
    """What a learned evader sees, ``(B, Ne, EVADER_OBS_FEATURES)`` (layout ``evader-obs-v1``).

    Inputs are the world's true state in the ENU world frame (metres, m/s, z up, origin
    the arena centre): evaders ``(B, Ne, 3)``, their exit points ``e_exit`` (on the rim),
    pursuers ``(B, Np, 3)``, ``p_active`` ``(B, Np)`` and episode time ``t_s`` ``(B,)``.
    Each evader sees in its *exit frame*: the ENU frame turned about z by the bearing of
    its exit point (+x from the arena centre toward the exit, +y 90° to its left, z up),
    so the observation does not depend on the deployment's bearing. Features, scaled
    by the scenario (``R`` the arena radius):

    - 0-2: its position, ``x / R``, ``y / R`` and ``(z - mid) / half`` of the altitude band;
    - 3-5: its velocity over ``evader.v_max_m_s``;
    - 6: the fence, ``(R - r) / R`` (``r`` its horizontal distance from the centre;
      negative beyond the rim, where it has escaped);
    - 7: ``t_s / max_time_s``;
    - then ``EVADER_OBS_PURSUERS`` slots of 8, the nearest active pursuers first: the
      pursuer's position relative to the evader over ``R`` (3), its velocity relative to
      the evader's over ``pursuer.v_max_m_s`` (3), the distance over ``R`` (1) and 1
      (present). Empty slots (fewer active pursuers) are all zero.

    Other evaders are not observed: each one flees for itself.
    """
    sc = scenario
    radius = sc.arena.radius_m
    lo, hi = sc.arena.alt_min_m, sc.arena.alt_max_m
    mid, half = 0.5 * (lo + hi), 0.5 * (hi - lo)
    c, s = _exit_frame(e_exit)
    pos = _to_frame(e_pos, c, s)
    own = [
        pos[..., :2] / radius,
        ((e_pos[..., 2] - mid) / half).unsqueeze(-1),
        _to_frame(e_vel, c, s) / sc.evader.v_max_m_s,
        ((radius - torch.linalg.vector_norm(e_pos[..., :2], dim=-1)) / radius).unsqueeze(-1),
        (t_s / sc.timing.max_time_s).view(-1, 1, 1).expand(*e_pos.shape[:2], 1),
    ]
    rel = p_pos.unsqueeze(1) - e_pos.unsqueeze(2)  # (B, Ne, Np, 3): evader -> pursuer
    rel_v = p_vel.unsqueeze(1) - e_vel.unsqueeze(2)
    dist = torch.linalg.vector_norm(rel, dim=-1)
    active = p_active.unsqueeze(1).expand_as(dist)
    key = torch.where(active, dist, torch.full_like(dist, math.inf))
    k = min(EVADER_OBS_PURSUERS, p_pos.shape[1])
    near_d, near_i = torch.topk(key, k, dim=-1, largest=False)
    present = torch.isfinite(near_d)
    idx3 = near_i.unsqueeze(-1).expand(-1, -1, -1, 3)
    c3, s3 = c.unsqueeze(-1), s.unsqueeze(-1)
    slot = torch.cat(
        (
            _to_frame(torch.gather(rel, 2, idx3), c3, s3) / radius,
            _to_frame(torch.gather(rel_v, 2, idx3), c3, s3) / sc.pursuer.v_max_m_s,
            (torch.gather(dist, 2, near_i) / radius).unsqueeze(-1),
            torch.ones_like(near_d).unsqueeze(-1),
        ),
        dim=-1,
    )
    slot = torch.where(present.unsqueeze(-1), slot, torch.zeros_like(slot))
    if k < EVADER_OBS_PURSUERS:
        pad = slot.new_zeros(*slot.shape[:2], EVADER_OBS_PURSUERS - k, _SLOT_FEATURES)
        slot = torch.cat((slot, pad), dim=2)
    return torch.cat((*own, slot.flatten(2)), dim=-1)


def learned_actions(
    cfg: EvaderConfig,
    limits: VehicleLimits,
    out: torch.Tensor,
    e_vel: torch.Tensor,
    e_exit: torch.Tensor,
) -> torch.Tensor:
    """A learned evader's network outputs ``(B, Ne, 4)`` as physical actions ``(B, Ne, 3)``.

    ``out[..., :3]`` is a velocity command in the exit frame (:func:`evader_observation`)
    in units of ``cfg.v_max_m_s``, clipped to the unit ball: the command is never faster
    than the scenario's evader may fly. ``out[..., 3]`` in ``[-1, 1]`` sets the loop
    gain from 1x to 4x ``cfg.velocity_gain_1_s`` (4x: the threat evader's break turn).
    The command is flown by :func:`~swarmcore.kinematics.velocity_to_action` within
    ``limits`` (load factor, tilt), like every scripted evader. Non-finite outputs are 0.
    """
    out = torch.nan_to_num(out.to(e_vel.dtype), nan=0.0, posinf=1.0, neginf=-1.0)
    out = out.clamp(-1.0, 1.0)
    v = out[..., :3]
    v = v / torch.linalg.vector_norm(v, dim=-1, keepdim=True).clamp_min(1.0)
    c, s = _exit_frame(e_exit)
    x, y = v[..., 0], v[..., 1]
    enu = torch.stack((c * x - s * y, s * x + c * y, v[..., 2]), dim=-1)
    scale = 1.0 + 0.5 * (_MAX_GAIN_SCALE - 1.0) * (out[..., 3:4] + 1.0)
    return velocity_to_action(e_vel, cfg.v_max_m_s * enu, cfg.velocity_gain_1_s * scale, limits)


def check_evader_policy(scenario: Scenario, evader_policy: EvaderNetwork | None) -> None:
    """A ``learned`` evader needs its network; every other strategy refuses one."""
    learned = scenario.evader.strategy == LEARNED_EVADER
    if learned and evader_policy is None:
        raise ValueError(
            f"scenario {scenario.name!r} flies the learned evader: give its network "
            "(evader_policy; policy.evader_net.load_evader reads a checkpoint)"
        )
    if evader_policy is not None and not learned:
        raise ValueError(
            f"an evader_policy flies the learned evader only; scenario {scenario.name!r} "
            f"flies {scenario.evader.strategy!r} (swarmcore.evader.with_evader)"
        )


def learned_evader(
    scenario: Scenario,
    limits: VehicleLimits,
    network: EvaderNetwork,
    e_pos: torch.Tensor,
    e_vel: torch.Tensor,
    e_exit: torch.Tensor,
    p_pos: torch.Tensor,
    p_vel: torch.Tensor,
    p_active: torch.Tensor,
    t_s: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor]:
    """A learned evader's actions ``(B, Ne, 3)`` and threat levels ``(B, Ne)``: one
    batched call of ``network`` on :func:`evader_observation`, through :func:`learned_actions`."""
    obs = evader_observation(scenario, e_pos, e_vel, e_exit, p_pos, p_vel, p_active, t_s)
    out = network(obs)
    expected = (*obs.shape[:2], EVADER_ACTION_SIZE)
    if tuple(out.shape) != expected:
        raise ValueError(f"the evader network must return shape {expected}, got {tuple(out.shape)}")
    action = learned_actions(scenario.evader, limits, out, e_vel, e_exit)
    return action, threat_level(scenario.evader, e_pos, p_pos, p_active)


def threat_level(
    cfg: EvaderConfig, e_pos: torch.Tensor, p_pos: torch.Tensor, p_active: torch.Tensor
) -> torch.Tensor:
    """``(B, Ne)`` threat level of every evader (THREAT_LOW/MEDIUM/HIGH, by the distance
    to its nearest active pursuer)."""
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
