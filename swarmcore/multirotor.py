"""A multirotor: rigid-body attitude under a cascaded attitude and rate controller, batched.

The second dynamics model (the thrust-vector point mass of ``kinematics`` stays the
default, unchanged). Same frames and shapes as ``kinematics``: ENU world, metres, batch
first ``(batch, agents, ...)``; the same action ``(theta, psi, n)`` (thrust direction and
load factor, clamped to the tilt and thrust limits) plus a heading setpoint
(:attr:`Multirotor.yaw_sp_rad`, the attitude setpoint's yaw; None holds the heading). Its
step has ``step_point_mass``'s signature, so ``BatchedWorld(dynamics="multirotor")`` (and
the mock, and ``eval --dynamics multirotor`` through it) flies it in place of the point
mass.

What it models, with the numbers of a stock quadrotor (defaults of ArduCopter 4.x and
PX4 v1.15, and the PX4 Gazebo Iris):

- attitude: the body is a rotation matrix, kept exactly as (body z, heading) with
  ``kinematics.body_axes``'s convention, integrated from body rates;
- attitude loop, thrust-vector priority: the tilt error (body z to the setpoint's) is
  corrected at ``ANGLE_P_1_S`` (ArduPilot ATC_ANG_RLL_P / PIT_P 4.5), the heading at
  ``YAW_P_1_S`` (ATC_ANG_YAW_P 4.5) but slewed at most ``yaw_rate_max`` (ATC_SLEW_YAW
  6000 cdeg/s = 60 deg/s) and faded out while the tilt error is large (PX4
  mc_att_control's reduced attitude with MC_YAW_WEIGHT; ArduPilot's thrust-vector
  heading): yaw never costs tilt tracking;
- rate loop: body rates follow their setpoint with ``RATE_TAU_S`` (0.05 s) under
  angular-acceleration limits (ATC_ACCEL_R_MAX / P_MAX 110000 cdeg/s^2, ATC_ACCEL_Y_MAX
  27000 cdeg/s^2) and a roll/pitch rate limit (PX4 MC_ROLLRATE_MAX 220 deg/s);
- motors: collective thrust lags the command, 0.0125 s up and 0.025 s down (PX4's Gazebo
  Iris, ``timeConstantUp`` / ``timeConstantDown`` of its motor model), through a thrust
  curve: the autopilot linearises with its MOT_THST_EXPO (0.65, AP_MotorsMulticopter's
  default) and the motors follow the airframe's real expo; equal, thrust is linear;
- quadratic drag ``k |v_air| v_air`` with ``k = g tan(tilt_max) / v_top^2``, so the top
  speed in level flight at the tilt limit is ``v_top`` (the scenario's ``v_max_m_s`` by
  default; stock SITL copters reach 12-15 m/s at their tilt limit);
- gusts: the air moves as an Ornstein-Uhlenbeck process of ``gust_sigma_m_s`` (1 m/s:
  MIL-F-8785C light turbulence near the ground) and correlation ``gust_tau_s``, driven by
  the world's seeded noise, so a seed fixes them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from swarmcore.kinematics import GRAVITY_M_S2, VehicleLimits, body_axes, thrust_direction

__all__ = ["AirframeConfig", "Multirotor", "heading_of", "thrust_curve"]

ANGLE_P_1_S = 4.5
YAW_P_1_S = 4.5
RATE_TAU_S = 0.05
# Tilt errors beyond this get no yaw correction at all (thrust-vector priority).
YAW_FADE_RAD = math.radians(30.0)
#: The longest integration substep (0.4 of the rate loop's time constant): a world step
#: of 0.1 s is flown in five.
MAX_SUBSTEP_S = 0.02


@dataclass(frozen=True)
class AirframeConfig:
    """A multirotor airframe; ``v_top_m_s`` None: the scenario's ``v_max_m_s``."""

    v_top_m_s: float | None = None
    yaw_rate_max_rad_s: float = math.radians(60.0)
    rate_max_rad_s: float = math.radians(220.0)
    accel_rp_max_rad_s2: float = math.radians(1100.0)
    accel_yaw_max_rad_s2: float = math.radians(270.0)
    motor_tau_up_s: float = 0.0125
    motor_tau_down_s: float = 0.025
    thrust_expo: float = 0.65  # the airframe's real curve
    thrust_expo_param: float = 0.65  # what the autopilot believes (MOT_THST_EXPO)
    gust_sigma_m_s: float = 1.0
    gust_tau_s: float = 2.0

    def __post_init__(self) -> None:
        if self.v_top_m_s is not None and not (0.0 < self.v_top_m_s < 200.0):
            raise ValueError(f"v_top_m_s must be in (0, 200) m/s, got {self.v_top_m_s}")
        for name in ("yaw_rate_max_rad_s", "rate_max_rad_s", "accel_rp_max_rad_s2"):
            if not getattr(self, name) > 0.0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")
        if not (-1.0 <= self.thrust_expo <= 1.0 and -1.0 <= self.thrust_expo_param <= 1.0):
            raise ValueError("thrust expos must be in [-1, 1]")
        if self.gust_sigma_m_s < 0.0 or self.gust_tau_s <= 0.0:
            raise ValueError("gust_sigma_m_s must be >= 0 and gust_tau_s > 0")


def thrust_curve(actuator: torch.Tensor, expo: float) -> torch.Tensor:
    """Normalised thrust of a normalised actuator output: ``(1 - e) a + e a^2``."""
    return (1.0 - expo) * actuator + expo * actuator * actuator


def _actuator_for(thrust: torch.Tensor, expo: float) -> torch.Tensor:
    """The autopilot's linearisation: the actuator output whose thrust is ``thrust``
    (AP_MotorsMulticopter::thrust_to_actuator), for thrust in [0, 1]."""
    if abs(expo) < 1e-6:
        return thrust
    return ((expo - 1.0) + torch.sqrt((1.0 - expo) ** 2 + 4.0 * expo * thrust)) / (2.0 * expo)


def heading_of(rot: torch.Tensor) -> torch.Tensor:
    """The yaw for which ``body_axes(rot[..., :, 2], yaw)`` is ``rot``: the horizontal
    direction in the plane of body x and body z."""
    x_b, z_b = rot[..., :, 0], rot[..., :, 2]
    h = x_b - (x_b[..., 2:3] / z_b[..., 2:3].clamp_min(1e-6)) * z_b
    return torch.atan2(h[..., 1], h[..., 0])


def _wrap(a: torch.Tensor) -> torch.Tensor:
    return torch.remainder(a + math.pi, 2 * math.pi) - math.pi


def _rodrigues(w_dt: torch.Tensor) -> torch.Tensor:
    """exp([w dt]x), ``(..., 3) -> (..., 3, 3)``."""
    angle = torch.linalg.vector_norm(w_dt, dim=-1, keepdim=True)
    axis = w_dt / angle.clamp_min(1e-12)
    x, y, z = axis.unbind(-1)
    zero = torch.zeros_like(x)
    k = torch.stack(
        (
            torch.stack((zero, -z, y), -1),
            torch.stack((z, zero, -x), -1),
            torch.stack((-y, x, zero), -1),
        ),
        -2,
    )
    s = torch.sin(angle).unsqueeze(-1)
    c = torch.cos(angle).unsqueeze(-1)
    eye = torch.eye(3, dtype=w_dt.dtype, device=w_dt.device).expand_as(k)
    return eye + s * k + (1.0 - c) * (k @ k)


class Multirotor:
    """The multirotor's own state (body rates, motor thrust, wind) for a ``(B, N)`` fleet,
    and its step. Position, velocity, body z and heading live with the caller (the
    world), as the point mass's do."""

    def __init__(
        self,
        shape: tuple[int, int],
        limits: VehicleLimits,
        airframe: AirframeConfig | None = None,
        *,
        dtype: torch.dtype = torch.float32,
        device: str | torch.device = "cpu",
    ) -> None:
        self.airframe = airframe or AirframeConfig()
        v_top = self.airframe.v_top_m_s or limits.v_max_m_s
        self.v_top_m_s = float(v_top)
        self.drag_1_m = GRAVITY_M_S2 * math.tan(limits.tilt_max_rad) / v_top**2
        self.rates_rad_s = torch.zeros(*shape, 3, dtype=dtype, device=device)  # FLU body
        self.thrust_n = torch.ones(*shape, dtype=dtype, device=device)  # load factor
        self.wind_enu_m_s = torch.zeros(*shape, 3, dtype=dtype, device=device)
        #: the attitude setpoint's heading ``(B, N)``; None holds the current heading
        self.yaw_sp_rad: torch.Tensor | None = None
        #: the tilt error (rad) after the last step, for tracking statistics
        self.tilt_error_rad = torch.zeros(*shape, dtype=dtype, device=device)

    def reset(self, mask: torch.Tensor | None = None) -> None:
        """At rest in hover (a new episode) for the episodes in the ``(B,)`` ``mask``
        (all when None): no body rates, hover thrust, still air."""
        if mask is None:
            self.rates_rad_s.zero_()
            self.thrust_n.fill_(1.0)
            self.wind_enu_m_s.zero_()
            self.tilt_error_rad.zero_()
            self.yaw_sp_rad = None
            return
        m2, m3 = mask.view(-1, 1), mask.view(-1, 1, 1)
        self.rates_rad_s = torch.where(m3, 0.0, self.rates_rad_s)
        self.thrust_n = torch.where(m2, 1.0, self.thrust_n)
        self.wind_enu_m_s = torch.where(m3, 0.0, self.wind_enu_m_s)
        self.tilt_error_rad = torch.where(m2, 0.0, self.tilt_error_rad)

    def step(
        self,
        pos: torch.Tensor,
        vel: torch.Tensor,
        thrust_dir: torch.Tensor,
        yaw: torch.Tensor,
        action: torch.Tensor,
        limits: VehicleLimits,
        dt_s: float,
        alt_band_m: tuple[float, float],
        noise: torch.Tensor | None,
        **_: object,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """One step of ``dt_s``, integrated in substeps of at most ``MAX_SUBSTEP_S`` (the
        rate loop's 0.05 s would not survive a 0.1 s world step); returns new ``(pos,
        vel, body z, heading)`` (``step_point_mass``'s contract). ``noise``: standard
        normal of ``vel``'s shape, drives the gusts (one draw per step)."""
        af = self.airframe
        action = limits.bounds.clamp(action)
        z_sp = thrust_direction(action[..., 0], action[..., 1])
        yaw_sp = self.yaw_sp_rad if self.yaw_sp_rad is not None else yaw
        # Gusts (Ornstein-Uhlenbeck air velocity, exact over the step).
        if noise is not None and af.gust_sigma_m_s > 0.0:
            a = math.exp(-dt_s / af.gust_tau_s)
            self.wind_enu_m_s = (
                a * self.wind_enu_m_s + af.gust_sigma_m_s * math.sqrt(1.0 - a * a) * noise
            )
        # Motors: the autopilot's linearisation, then the airframe's real curve.
        n_max = limits.n_max
        demand = (action[..., 2] / n_max).clamp(0.0, 1.0)
        target = thrust_curve(_actuator_for(demand, af.thrust_expo_param), af.thrust_expo) * n_max
        acc_max = torch.tensor(
            [af.accel_rp_max_rad_s2, af.accel_rp_max_rad_s2, af.accel_yaw_max_rad_s2],
            dtype=vel.dtype,
            device=vel.device,
        )
        n_sub = max(1, math.ceil(dt_s / MAX_SUBSTEP_S - 1e-9))
        h = dt_s / n_sub
        rot = body_axes(thrust_dir, yaw)
        for _substep in range(n_sub):
            rot = self._attitude(rot, z_sp, yaw_sp, acc_max, h)
            tau = torch.where(target > self.thrust_n, af.motor_tau_up_s, af.motor_tau_down_s)
            self.thrust_n = self.thrust_n + (target - self.thrust_n) * (1.0 - torch.exp(-h / tau))
            air = vel - self.wind_enu_m_s
            drag = -self.drag_1_m * torch.linalg.vector_norm(air, dim=-1, keepdim=True) * air
            acc_lin = GRAVITY_M_S2 * self.thrust_n.unsqueeze(-1) * rot[..., :, 2] + drag
            acc_lin[..., 2] -= GRAVITY_M_S2
            vel = vel + acc_lin * h
            pos = pos + vel * h
        new_z = rot[..., :, 2] / torch.linalg.vector_norm(rot[..., :, 2], dim=-1, keepdim=True)
        new_yaw = heading_of(rot)
        self.tilt_error_rad = torch.acos((new_z * z_sp).sum(-1).clamp(-1.0, 1.0))
        pos, vel = pos.clone(), vel.clone()
        z = pos[..., 2]
        below, above = z < alt_band_m[0], z > alt_band_m[1]
        pos[..., 2] = z.clamp(alt_band_m[0], alt_band_m[1])
        vz = vel[..., 2]
        vel[..., 2] = torch.where(
            below, vz.clamp_min(0.0), torch.where(above, vz.clamp_max(0.0), vz)
        )
        return pos, vel, new_z, new_yaw

    def _attitude(
        self,
        rot: torch.Tensor,
        z_sp: torch.Tensor,
        yaw_sp: torch.Tensor,
        acc_max: torch.Tensor,
        h: float,
    ) -> torch.Tensor:
        """One substep of the attitude and rate loops; the new body rotation."""
        af = self.airframe
        z_b = rot[..., :, 2]
        # Attitude loop: tilt first, heading within what the tilt error leaves.
        axis = torch.linalg.cross(z_b, z_sp, dim=-1)
        sin_a = torch.linalg.vector_norm(axis, dim=-1)
        tilt_err = torch.atan2(sin_a, (z_b * z_sp).sum(-1))
        unit = axis / sin_a.clamp_min(1e-9).unsqueeze(-1)
        axis_b = (rot.transpose(-1, -2) @ unit.unsqueeze(-1)).squeeze(-1)
        rate_xy = ANGLE_P_1_S * tilt_err.unsqueeze(-1) * axis_b[..., :2]
        xy_norm = torch.linalg.vector_norm(rate_xy, dim=-1, keepdim=True)
        rate_xy = rate_xy * (af.rate_max_rad_s / xy_norm.clamp_min(af.rate_max_rad_s))
        weight = (1.0 - tilt_err / YAW_FADE_RAD).clamp(0.0, 1.0)
        yaw_err = _wrap(yaw_sp - heading_of(rot))
        yaw_rate = (YAW_P_1_S * yaw_err).clamp(-af.yaw_rate_max_rad_s, af.yaw_rate_max_rad_s)
        rate_sp = torch.cat((rate_xy, (yaw_rate * weight).unsqueeze(-1)), dim=-1)
        # Rate loop under the angular-acceleration limits.
        acc = (rate_sp - self.rates_rad_s) / RATE_TAU_S
        acc = torch.maximum(torch.minimum(acc, acc_max), -acc_max)
        self.rates_rad_s = self.rates_rad_s + acc * h
        return rot @ _rodrigues(self.rates_rad_s * h)
