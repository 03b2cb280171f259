"""Fly the thrust a learned policy means on an airframe with drag.

The learned policies were trained on the point mass: thrust ``g (n u - e_z)`` is the
whole acceleration, and a hard clip holds the speed at ``v_max`` whatever the tilt. On a
real multirotor drag takes its share (``k |v| v``, quadratic in the airspeed) and sets
the top speed at the tilt limit, so the same command flies slower: in the world model
the shipped BRNN took 36 % longer to capture on the multirotor (3v1-fan, 3v1-triangle)
and flew at the tilt its point-mass training had taught, where only the full tilt holds
20 m/s (BENCHMARKS.md, "Transfer to a multirotor").

:class:`DragCompensator` adds the drag back to the command, as a velocity controller's
feed-forward does: ``k`` is fitted online per vehicle from what the ground station
observes (velocity, attitude, the thrust it commanded: :class:`policy.heuristic.DragObserver`,
the rule-based pursuer's own), never read from a vehicle model, and the compensated
thrust is fitted into the limits with vertical priority (altitude first, as the
autopilots' position controllers saturate: :func:`swarmcore.kinematics.thrust_to_action`).
On the point mass the fit finds nothing (the speed clip is left out of it) and the
actions barely move. The policy is not retrained: the compensation is the bridge's
(``vehicles.drag_ff``, ``swarmctl engage --drag-ff``) and, to measure it in the world
model, :class:`DragCompensated` wraps a policy (``swarmctl eval --drag-ff``).
"""

from __future__ import annotations

import torch

from policy.base import Policy
from policy.heuristic import DragObserver
from swarmcore.kinematics import GRAVITY_M_S2, VehicleLimits, thrust_direction, thrust_to_action
from swarmcore.scenario import Scenario
from swarmcore.world import TeamState, limits_of

__all__ = ["DRAG_FF_SUFFIX", "DragCompensated", "DragCompensator", "compensates_drag"]


#: The name of a policy flown with drag compensation is its own and this
#: (``brnn+drag-ff``): eval's rows, the benches and scripts that take such names.
DRAG_FF_SUFFIX = "+drag-ff"


def compensates_drag(policy: object) -> bool:
    """Whether ``policy`` cancels drag itself (the rule-based pursuer's feed-forward;
    ``intercept`` has none)."""
    return getattr(policy, "drag", None) is not None


class DragCompensator:
    """Per vehicle: the fitted drag added to each action's thrust.

    Call :meth:`apply` once per step with the state the action was computed from, and
    :meth:`commanded` with the action finally flown (after any clip), which the next
    step's fit compares with the acceleration it observes.
    """

    def __init__(self, limits: VehicleLimits) -> None:
        self.limits = limits
        self.observer = DragObserver(limits)

    def apply(self, state: TeamState, action: torch.Tensor) -> torch.Tensor:
        """``action`` ``(B, N, 3)`` with ``k |v| v`` added to its thrust, within limits."""
        ff = self.observer.observe(state).to(action.dtype)
        thrust = action[..., 2:3] * thrust_direction(action[..., 0], action[..., 1])
        return thrust_to_action(thrust + ff / GRAVITY_M_S2, self.limits, vertical_priority=True)

    def commanded(self, action: torch.Tensor) -> None:
        self.observer.commanded(action)


class DragCompensated:
    """``inner`` with its thrust drag-compensated: ``<name>+drag-ff``.

    The inner policy sees the state as it would flown bare (``evaluate``'s whole batch);
    a policy that cancels drag itself is refused (the drag would be counted twice).
    """

    def __init__(self, inner: Policy, scenario: Scenario) -> None:
        if compensates_drag(inner):
            raise ValueError(f"{inner.name} cancels drag itself; drag-ff would add it twice")
        self.inner = inner
        self.name = inner.name + DRAG_FF_SUFFIX
        self.sha256: str | None = getattr(inner, "sha256", None)  # the checkpoint it flies
        self.comp = DragCompensator(limits_of(scenario.pursuer))
        self.drag = self.comp.observer  # it cancels drag itself now: never wrapped twice

    def act(self, state: TeamState) -> torch.Tensor:
        action = self.comp.apply(state, self.inner.act(state))
        self.comp.commanded(action)
        return action
