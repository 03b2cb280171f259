"""From a network's output in ``[-1, 1]^3`` to a physical action, and back.

Two heads, named in every checkpoint:

- ``angles``: the paper's action space mapped linearly by
  :meth:`~swarmcore.kinematics.ActionBounds.from_unit` (elevation, ENU azimuth, load
  factor). Its azimuth wraps at ±π: heading west is the two ends of the output range,
  a discontinuity a tanh network learns badly.
- ``thrust`` (the default, a decision): the output is the commanded thrust vector in
  units of g, ``T = n_max (u_x, u_y, u_z) + e_z`` (zero output hovers), converted to
  ``(a_theta, a_psi, a_n)`` with the vehicle's tilt and load limits. It is the same
  action space, reparameterised so that it is continuous everywhere; the world still
  receives ``(a_theta, a_psi, a_n)`` and clamps it.
"""

from __future__ import annotations

from typing import Literal

import torch

from swarmcore.kinematics import VehicleLimits, thrust_direction

__all__ = ["ActionHead", "action_to_unit", "unit_to_action"]

ActionHead = Literal["thrust", "angles"]


def unit_to_action(unit: torch.Tensor, limits: VehicleLimits, head: ActionHead) -> torch.Tensor:
    """Physical ``(..., 3)`` actions from network outputs ``(..., 3)`` in ``[-1, 1]``."""
    bounds = limits.bounds
    unit = unit.clamp(-1.0, 1.0)
    if head == "angles":
        return bounds.from_unit(unit)
    thrust = unit * limits.n_max
    thrust = torch.cat((thrust[..., :2], thrust[..., 2:3] + 1.0), dim=-1)
    norm = thrust.norm(dim=-1).clamp_min(1e-6)
    theta = torch.asin((thrust[..., 2] / norm).clamp(-1.0, 1.0))
    theta = theta.clamp(bounds.theta_min_rad, bounds.theta_max_rad)
    psi = torch.atan2(thrust[..., 1], thrust[..., 0])
    # With the tilt clamped, keep the vertical component (as the velocity loop does).
    n = torch.maximum(norm, thrust[..., 2] / torch.sin(theta).clamp_min(1e-6))
    n = n.clamp(bounds.n_min, bounds.n_max)
    return torch.stack((theta, psi, n), dim=-1)


def action_to_unit(action: torch.Tensor, limits: VehicleLimits, head: ActionHead) -> torch.Tensor:
    """The network output that produces ``action`` (clamped into ``[-1, 1]``)."""
    if head == "angles":
        return limits.bounds.to_unit(action)
    thrust = action[..., 2:3] * thrust_direction(action[..., 0], action[..., 1])
    thrust = torch.cat((thrust[..., :2], thrust[..., 2:3] - 1.0), dim=-1)
    return (thrust / limits.n_max).clamp(-1.0, 1.0)
