"""What the mock autopilot's controllers make of its demands: the world's actions.

Each world step every pursuer's state machine (``pursuer.py``) states a :class:`Demand`;
:func:`autopilot_actions` turns them, batched over the fleet, into the world's
``(theta, psi, n)`` actions of the thrust-vector model (``swarmcore.kinematics``): the
hold position loop (AUTO.LOITER / LOITER / BRAKE, take-offs, position setpoints), the
level-off velocity loop, attitude setpoints read as a thrust direction and a load factor
(or, ArduPilot's default, a climb rate), and no thrust when disarmed.
:func:`free_flight` moves the pursuers alone while the world waits (a take-off before
the engagement, or after the episode ended).

The pursuers fly the point mass (``"pointmass"``, the default) or a multirotor
(``"multirotor"``, :mod:`swarmcore.multirotor`: attitude and rate loops, motor lag, drag,
gusts), which also follows the heading of the attitude setpoint (:func:`autopilot_actions`
returns it beside the actions; holds keep the current heading).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch

from swarmcore.frames import thrust_dir_yaw_from_q_ned_np
from swarmcore.kinematics import GRAVITY_M_S2, VehicleLimits, velocity_to_action
from swarmcore.world import BatchedWorld

__all__ = [
    "CLIMB_GAIN_1_S",
    "HOLD_POS_GAIN_1_S",
    "HOLD_SPEED_MAX_M_S",
    "HOLD_VEL_GAIN_1_S",
    "Demand",
    "Dynamics",
    "autopilot_actions",
    "free_flight",
]

#: The pursuers' model (``swarmcore.world.DYNAMICS``).
Dynamics = Literal["pointmass", "multirotor"]

# The hold (AUTO.LOITER / LOITER / BRAKE) position loop of the mock autopilot.
HOLD_POS_GAIN_1_S = 0.8
HOLD_VEL_GAIN_1_S = 2.0
HOLD_SPEED_MAX_M_S = 8.0
CLIMB_GAIN_1_S = 2.0


@dataclass(frozen=True)
class Demand:
    """What a pursuer's autopilot commands for the next world step.

    ``off``: disarmed, no thrust. ``hold``: position loop to ``target_enu_m`` (at most
    ``speed_m_s`` when given: a take-off climbs at the autopilot's climb rate).
    ``level``: velocity loop to rest. ``attitude``: thrust direction from ``q_ned`` with
    load factor ``load_factor``. ``attitude_climb``: thrust direction from ``q_ned``,
    vertical thrust chosen to climb at ``climb_m_s`` (ArduPilot's default reading).
    """

    kind: Literal["off", "hold", "level", "attitude", "attitude_climb"]
    target_enu_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    q_ned: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)
    load_factor: float = 1.0
    climb_m_s: float = 0.0
    speed_m_s: float | None = None


def autopilot_actions(
    demands: list[Demand],
    pos: torch.Tensor,
    vel: torch.Tensor,
    yaw: torch.Tensor,
    limits: VehicleLimits,
) -> tuple[torch.Tensor, torch.Tensor]:
    """``(Np, 3)`` world actions from every pursuer's autopilot demand, and the ``(Np,)``
    heading setpoints (the attitude setpoint's yaw; the current heading otherwise).

    ``pos``, ``vel`` ``(Np, 3)`` ENU and ``yaw`` ``(Np,)``: the pursuers' state now.
    Each controller runs batched over all pursuers, and only when some pursuer needs
    it: the world step, not this, should bound the mock's speedup.
    """
    kinds = [d.kind for d in demands]
    dtype = pos.dtype
    out = torch.empty(len(demands), 3, dtype=dtype)
    yaw_sp = yaw.clone()

    loop_idx = [i for i, k in enumerate(kinds) if k in ("hold", "level")]
    if loop_idx:
        targets = torch.tensor([d.target_enu_m for d in demands], dtype=dtype)
        holding = torch.tensor([k == "hold" for k in kinds]).unsqueeze(-1)
        err = (targets - pos) * HOLD_POS_GAIN_1_S
        vmax_all = min(HOLD_SPEED_MAX_M_S, limits.v_max_m_s)
        caps = [d.speed_m_s for d in demands]
        vmax: torch.Tensor | float = vmax_all
        if any(c is not None for c in caps):  # a take-off climbs at its own rate
            vmax = torch.tensor(
                [vmax_all if c is None else min(vmax_all, c) for c in caps], dtype=dtype
            ).unsqueeze(-1)
        speed = err.norm(dim=-1, keepdim=True).clamp_min(1e-9)
        vel_des = torch.where(holding, err * (vmax / speed).clamp(max=1.0), 0.0)
        # Limit the demanded acceleration so the tilt never saturates: a saturated
        # tilt with the attitude lag would trade altitude for braking.
        acc = HOLD_VEL_GAIN_1_S * (vel_des - vel)
        acc_h_max = 0.6 * GRAVITY_M_S2 * math.tan(limits.tilt_max_rad)
        acc_h = acc[:, :2].norm(dim=-1, keepdim=True).clamp_min(1e-9)
        acc_xy = acc[:, :2] * (acc_h_max / acc_h).clamp(max=1.0)
        acc_z = acc[:, 2:].clamp(-0.5 * GRAVITY_M_S2, 0.5 * GRAVITY_M_S2)
        vel_cmd = vel + torch.cat((acc_xy, acc_z), dim=-1) / HOLD_VEL_GAIN_1_S
        out[loop_idx] = velocity_to_action(vel, vel_cmd, HOLD_VEL_GAIN_1_S, limits)[loop_idx]

    att_idx = [i for i, k in enumerate(kinds) if k in ("attitude", "attitude_climb")]
    if att_idx:
        # numpy float64 for a handful of vehicles: torch's per-op cost made this branch
        # a tenth of a lockstep engagement.
        thrust_dir, sp_yaw = thrust_dir_yaw_from_q_ned_np(np.array([d.q_ned for d in demands]))
        theta = np.arcsin(np.clip(thrust_dir[:, 2], -1.0, 1.0))
        horiz = np.hypot(thrust_dir[:, 0], thrust_dir[:, 1])
        # A level setpoint has no thrust azimuth; the world's azimuth is the heading.
        psi = np.where(horiz > 1e-6, np.arctan2(thrust_dir[:, 1], thrust_dir[:, 0]), sp_yaw)
        n_att = np.array([d.load_factor for d in demands], dtype=np.float64)
        climb = np.array([d.climb_m_s for d in demands], dtype=np.float64)
        v_up = vel[:, 2].double().numpy()
        n_climb = (1.0 + CLIMB_GAIN_1_S * (climb - v_up) / GRAVITY_M_S2) / np.maximum(
            np.sin(theta), 0.1
        )
        is_climb = np.array([k == "attitude_climb" for k in kinds])
        n = np.where(is_climb, n_climb, n_att)
        att = torch.from_numpy(np.stack((theta, psi, n), -1)).to(dtype)
        out[att_idx] = att[att_idx]
        yaw_sp[att_idx] = torch.from_numpy(sp_yaw).to(dtype)[att_idx]

    off_idx = [i for i, k in enumerate(kinds) if k == "off"]
    if off_idx:
        out[off_idx, 0] = math.pi / 2
        out[off_idx, 1] = yaw[off_idx]
        out[off_idx, 2] = 0.0
    return out, yaw_sp


def free_flight(world: BatchedWorld, action: torch.Tensor, band_m: tuple[float, float]) -> None:
    """Move the pursuers alone by one step under ``(1, Np, 3)`` actions (no noise); the
    world's evaders and episode time stay where they are."""
    w = world
    w.p_pos, w.p_vel, w.p_dir, w.p_yaw = w.pursuer_step(
        w.p_pos, w.p_vel, w.p_dir, w.p_yaw, action, w.p_limits, w.dt_s, band_m, None
    )
