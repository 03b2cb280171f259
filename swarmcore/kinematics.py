"""The 3-DOF thrust-vector point mass (paper §2.3.2), batched.

Frame: ENU world frame, metres, z up. Shapes are batch first: ``(batch, agents, 3)``.

An action is ``a = (a_theta, a_psi, a_n)``: elevation and azimuth of the commanded thrust
direction ``u = (cos θ cos ψ, cos θ sin ψ, sin θ)`` and the load factor ``a_n``. The
acceleration is ``g (a_n u_att - e_z) + ω`` where ``u_att`` is the *achieved* thrust
direction, which follows ``u`` with a first-order lag (``attitude_tau_s``). Speed is
limited to ``v_max``. This is the paper's equation read as the standard thrust-vector
point mass: it maps one to one onto a multicopter attitude + thrust setpoint (body z along
``u``, yaw = ``a_psi``, thrust = ``a_n`` x hover thrust).

Elevation is bounded below by the tilt limit: ``θ >= 90° - tilt_max``; a multicopter
cannot point its thrust below the horizon.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

__all__ = [
    "GRAVITY_M_S2",
    "ActionBounds",
    "VehicleLimits",
    "attitude_rpy",
    "body_axes",
    "body_z_of",
    "step_point_mass",
    "thrust_direction",
    "thrust_to_action",
    "velocity_to_action",
]

GRAVITY_M_S2 = 9.80665


@dataclass(frozen=True)
class ActionBounds:
    """Physical bounds of an action ``(a_theta_rad, a_psi_rad, a_n)``."""

    theta_min_rad: float
    theta_max_rad: float
    psi_min_rad: float
    psi_max_rad: float
    n_min: float
    n_max: float

    def low(self) -> list[float]:
        return [self.theta_min_rad, self.psi_min_rad, self.n_min]

    def high(self) -> list[float]:
        return [self.theta_max_rad, self.psi_max_rad, self.n_max]

    def clamp(self, action: torch.Tensor) -> torch.Tensor:
        low = torch.tensor(self.low(), dtype=action.dtype, device=action.device)
        high = torch.tensor(self.high(), dtype=action.dtype, device=action.device)
        return torch.maximum(torch.minimum(action, high), low)

    def from_unit(self, unit: torch.Tensor) -> torch.Tensor:
        """Map a network's output in ``[-1, 1]^3`` onto the physical bounds."""
        low = torch.tensor(self.low(), dtype=unit.dtype, device=unit.device)
        high = torch.tensor(self.high(), dtype=unit.dtype, device=unit.device)
        return low + (unit.clamp(-1.0, 1.0) + 1.0) * 0.5 * (high - low)

    def to_unit(self, action: torch.Tensor) -> torch.Tensor:
        low = torch.tensor(self.low(), dtype=action.dtype, device=action.device)
        high = torch.tensor(self.high(), dtype=action.dtype, device=action.device)
        return (2.0 * (action - low) / (high - low) - 1.0).clamp(-1.0, 1.0)


@dataclass(frozen=True)
class VehicleLimits:
    v_max_m_s: float
    n_max: float
    tilt_max_rad: float
    attitude_tau_s: float
    accel_sigma_m_s2: float

    @property
    def bounds(self) -> ActionBounds:
        return ActionBounds(
            theta_min_rad=math.pi / 2 - self.tilt_max_rad,
            theta_max_rad=math.pi / 2,
            psi_min_rad=-math.pi,
            psi_max_rad=math.pi,
            n_min=0.0,
            n_max=self.n_max,
        )


def thrust_direction(theta: torch.Tensor, psi: torch.Tensor) -> torch.Tensor:
    """Unit thrust direction (ENU) from elevation and azimuth, shape ``theta.shape + (3,)``."""
    c = torch.cos(theta)
    return torch.stack((c * torch.cos(psi), c * torch.sin(psi), torch.sin(theta)), dim=-1)


def _wrap(angle: torch.Tensor) -> torch.Tensor:
    return torch.remainder(angle + math.pi, 2 * math.pi) - math.pi


def step_point_mass(
    pos: torch.Tensor,
    vel: torch.Tensor,
    thrust_dir: torch.Tensor,
    yaw: torch.Tensor,
    action: torch.Tensor,
    limits: VehicleLimits,
    dt_s: float,
    alt_band_m: tuple[float, float],
    noise: torch.Tensor | None,
    *,
    v_max_m_s: torch.Tensor | None = None,
    attitude_tau_s: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """One step of the point mass; returns new ``(pos, vel, thrust_dir, yaw)``.

    ``action`` is ``(..., 3)`` in physical units and is clamped to the limits here, so a
    policy, the mock SITL and the bridge cannot command more than the vehicle can do.
    ``noise`` is standard normal of ``vel``'s shape (scaled here) or None.
    ``v_max_m_s`` / ``attitude_tau_s``: per-vehicle values ``(..., 1)`` instead of the
    limits' (domain randomisation); None: the limits'.
    """
    action = limits.bounds.clamp(action)
    u_cmd = thrust_direction(action[..., 0], action[..., 1])
    alpha: float | torch.Tensor
    if attitude_tau_s is None:
        alpha = 1.0 - math.exp(-dt_s / limits.attitude_tau_s)
        alpha_yaw: float | torch.Tensor = alpha
    else:
        # In double precision, as the scalar path: the same lag gives the same bits.
        alpha = (1.0 - torch.exp(-dt_s / attitude_tau_s.double())).to(vel.dtype)
        alpha_yaw = alpha[..., 0]
    new_dir = thrust_dir + alpha * (u_cmd - thrust_dir)
    new_dir = new_dir / torch.linalg.vector_norm(new_dir, dim=-1, keepdim=True).clamp_min(1e-9)
    new_yaw = _wrap(yaw + alpha_yaw * _wrap(action[..., 1] - yaw))

    acc = GRAVITY_M_S2 * action[..., 2:3] * new_dir
    acc[..., 2] -= GRAVITY_M_S2
    if noise is not None and limits.accel_sigma_m_s2 > 0:
        acc = acc + limits.accel_sigma_m_s2 * noise
    new_vel = vel + acc * dt_s
    speed = torch.linalg.vector_norm(new_vel, dim=-1, keepdim=True)
    if v_max_m_s is None:
        new_vel = new_vel * (limits.v_max_m_s / speed.clamp_min(limits.v_max_m_s))
    else:
        # ``float / tensor`` is ``tensor.reciprocal() * float``: the same bits as above.
        new_vel = new_vel * (torch.maximum(speed, v_max_m_s).reciprocal() * v_max_m_s)
    new_pos = pos + new_vel * dt_s

    # Floor and ceiling (terrain and airspace ceiling): stop vertical motion at the band.
    z = new_pos[..., 2]
    below = z < alt_band_m[0]
    above = z > alt_band_m[1]
    new_pos[..., 2] = z.clamp(alt_band_m[0], alt_band_m[1])
    vz = new_vel[..., 2]
    new_vel[..., 2] = torch.where(
        below, vz.clamp_min(0.0), torch.where(above, vz.clamp_max(0.0), vz)
    )
    return new_pos, new_vel, new_dir, new_yaw


def velocity_to_action(
    vel: torch.Tensor,
    vel_des: torch.Tensor,
    gain_1_s: float | torch.Tensor,
    limits: VehicleLimits,
    *,
    vertical_priority: bool = False,
) -> torch.Tensor:
    """A velocity loop: the action whose thrust tracks ``vel_des``.

    Desired acceleration ``k (v_des - v)`` plus gravity compensation gives the thrust
    vector in units of g; its norm is the load factor, its direction the action angles,
    both clamped to the vehicle's limits. The evader and the rule-based pursuer fly with it.

    When the tilt limit clamps the direction, ``vertical_priority`` picks what gives:

    - ``False`` (the frozen world's evaders, calibrated with it): the load factor keeps
      at least the demanded norm, so a demand beyond the tilt limit (a hard turn, a
      steep dive) is flown as a climb at the limit's elevation;
    - ``True`` (the pursuers): the load factor keeps the demanded *vertical* component
      and the horizontal one gives, as ArduPilot's and PX4's position controllers
      saturate (altitude before speed: PX4 ``PositionControl`` limits the horizontal
      thrust to what the tilt leaves; ArduPilot's ``AC_PosControl`` the lean angle); a
      descent demand beyond free fall gives zero thrust, never a climb.
    """
    thrust = gain_1_s * (vel_des - vel) / GRAVITY_M_S2
    thrust[..., 2] += 1.0
    return thrust_to_action(thrust, limits, vertical_priority=vertical_priority)


def thrust_to_action(
    thrust: torch.Tensor, limits: VehicleLimits, *, vertical_priority: bool = False
) -> torch.Tensor:
    """The action ``(elevation, azimuth, n)`` of a thrust vector in units of g (ENU),
    clamped to the vehicle's limits: the tail of :func:`velocity_to_action` (its
    docstring says what ``vertical_priority`` gives up at the tilt limit)."""
    norm = torch.linalg.vector_norm(thrust, dim=-1).clamp_min(1e-9)
    theta_des = torch.asin((thrust[..., 2] / norm).clamp(-1.0, 1.0))
    psi = torch.atan2(thrust[..., 1], thrust[..., 0])
    bounds = limits.bounds
    theta = theta_des.clamp(bounds.theta_min_rad, bounds.theta_max_rad)
    vertical_n = thrust[..., 2] / torch.sin(theta).clamp_min(1e-6)
    if vertical_priority:
        n = torch.where(theta_des < bounds.theta_min_rad, vertical_n, norm)
    else:
        n = torch.maximum(norm, vertical_n)
    n = n.clamp(0.0, bounds.n_max)
    return torch.stack((theta, psi, n), dim=-1)


def body_axes(thrust_dir: torch.Tensor, yaw: torch.Tensor) -> torch.Tensor:
    """Rotation matrix ENU <- FLU body, ``(..., 3, 3)``, of a vehicle whose body z is
    ``thrust_dir`` and whose heading is ``yaw`` (counter-clockwise from east).

    Body x is the heading ``(cos yaw, sin yaw, 0)`` projected onto the plane normal to
    body z, so the vehicle tilts its nose toward the azimuth it accelerates in.
    """
    z_b = thrust_dir
    heading = torch.stack((torch.cos(yaw), torch.sin(yaw), torch.zeros_like(yaw)), dim=-1)
    x_b = heading - (heading * z_b).sum(-1, keepdim=True) * z_b
    x_b = x_b / torch.linalg.vector_norm(x_b, dim=-1, keepdim=True).clamp_min(1e-9)
    y_b = torch.linalg.cross(z_b, x_b, dim=-1)
    return torch.stack((x_b, y_b, z_b), dim=-1)


def attitude_rpy(thrust_dir: torch.Tensor, yaw: torch.Tensor) -> torch.Tensor:
    """ZYX Euler angles ``(roll, pitch, yaw)`` in ENU/FLU, radians, ``(..., 3)``.

    ``R = Rz(yaw) Ry(pitch) Rx(roll)``; in FLU a positive pitch lowers the nose.
    """
    rot = body_axes(thrust_dir, yaw)
    pitch = torch.asin((-rot[..., 2, 0]).clamp(-1.0, 1.0))
    roll = torch.atan2(rot[..., 2, 1], rot[..., 2, 2])
    yaw_out = torch.atan2(rot[..., 1, 0], rot[..., 0, 0])
    return torch.stack((roll, pitch, yaw_out), dim=-1)


def body_z_of(rpy: torch.Tensor) -> torch.Tensor:
    """Body z (the thrust axis, ENU) of ZYX Euler angles ``(roll, pitch, yaw)`` in
    ENU/FLU (:func:`attitude_rpy`'s convention, its inverse for the thrust axis), ``(..., 3)``."""
    r, p, y = rpy.unbind(-1)
    cr, sr, cp, sp = torch.cos(r), torch.sin(r), torch.cos(p), torch.sin(p)
    cy, sy = torch.cos(y), torch.sin(y)
    return torch.stack((cy * sp * cr + sy * sr, sy * sp * cr - cy * sr, cp * cr), dim=-1)
