"""The paper's rule-based baseline (ref. [35]): each pursuer flies at its nearest evader
at full speed.

"At full speed" is a velocity command of ``v_max`` along the line of sight, flown by the
velocity loop the evaders use (``swarmcore.kinematics.velocity_to_action``), in its
vertical-priority form: at the tilt limit the demanded vertical thrust is kept and the
horizontal gives, as an autopilot's position controller saturates. No lead, no
coordination, no role assignment. That naivety is what the learned policies are
measured against.

On a real airframe drag sets the top speed, and a proportional velocity loop settles where
its error pays for the drag: at 1.5 /s against a quad whose drag makes 20 m/s its top
speed at the 50° tilt limit, 15.4 m/s. The rule-based pursuer therefore cancels the drag
it measures, as a real velocity controller's feed-forward does (:class:`DragObserver`):
from its own observations (velocity, attitude, the thrust it commanded) it fits a
quadratic drag coefficient per vehicle, online, and adds ``k |v| v`` to the loop's
acceleration. It never reads the vehicle's model. In the frozen point-mass world there
is no drag to find: the only unmodelled acceleration is the zero-mean process noise, and
the speed clip (a step whose speed ends at ``v_max``) is left out of the fit, so the
estimate stays near zero and the figures of ``docs/calibration.md`` do not move (measured
in BENCHMARKS.md's transfer section). ``drag_ff=False`` flies the plain P loop.
"""

from __future__ import annotations

import math

import torch

from swarmcore.kinematics import GRAVITY_M_S2, VehicleLimits, body_z_of, velocity_to_action
from swarmcore.scenario import Scenario
from swarmcore.world import TeamState, limits_of

__all__ = [
    "DragObserver",
    "HeuristicPursuer",
    "InterceptPursuer",
    "body_z_of",
    "lead_time_s",
    "nearest_evader",
]

#: Velocity-loop gain of the rule-based pursuer [1/s]; the evaders fly with theirs.
HEURISTIC_GAIN_1_S = 1.5
#: Memory of the drag fit [s]: older observations fade with this time constant.
DRAG_MEMORY_S = 3.0
#: Steps that the commanded thrust alone would end within this share of ``v_max`` are
#: left out of the fit: a speed clip (the point mass's) removes acceleration there, and
#: that is not drag.
CLIP_MARGIN = 0.01
#: Observation gaps longer than this [s] give no sample (a stale telemetry tick).
MAX_SAMPLE_DT_S = 1.0


class DragObserver:
    """An online fit of a quadratic drag coefficient ``k`` [1/m] per vehicle, from what a
    pursuer observes: ``a_drag = -k |v| v``.

    Each step (``t_s`` advanced by ``dt``) compares the measured acceleration
    ``(v - v_prev) / dt`` with the one the commanded load factor ``n`` would give along the
    observed thrust axis, ``g (n z - e_z)``; the shortfall along the velocity, against
    ``|v|^2``, is a sample of ``k``, fitted by least squares with exponential forgetting
    (``DRAG_MEMORY_S``). A prior of one sample at a quarter of ``v_max`` keeps the fit at
    zero until the vehicle has flown fast. Not sampled: the first observation, gaps over
    ``MAX_SAMPLE_DT_S``, steps the thrust alone would end near ``v_max``, where a speed
    clip could act (``CLIP_MARGIN``). An episode whose
    ``t_s`` goes back (a new episode in the same batch row), or a state of another shape,
    starts the fit again. The coefficient used is clamped to ``[0, k_cap]``, with ``k_cap``
    four times the drag that would make ``v_max`` the top speed at the tilt limit.
    """

    def __init__(self, limits: VehicleLimits, *, memory_s: float = DRAG_MEMORY_S) -> None:
        if not memory_s > 0.0:
            raise ValueError(f"memory_s must be positive, got {memory_s}")
        self.limits = limits
        self.memory_s = memory_s
        v = limits.v_max_m_s
        self.k_cap_1_m = 4.0 * GRAVITY_M_S2 * math.tan(limits.tilt_max_rad) / (v * v)
        self._prior = (0.25 * v * v) ** 2
        self._num: torch.Tensor | None = None
        self._den: torch.Tensor | None = None
        self._v: torch.Tensor | None = None
        self._t: torch.Tensor | None = None
        self._n: torch.Tensor | None = None

    def reset(self) -> None:
        self._num = self._den = self._v = self._t = self._n = None

    @property
    def k_1_m(self) -> torch.Tensor | None:
        """The fitted coefficient ``(B, N)``, clamped as used (None before any state)."""
        if self._num is None or self._den is None:
            return None
        return (self._num / (self._den + self._prior)).clamp(0.0, self.k_cap_1_m)

    def observe(self, state: TeamState) -> torch.Tensor:
        """Take in one observation; the drag acceleration ``k |v| v`` to cancel ``(B, N, 3)``."""
        vel = state.p_vel
        shape = tuple(vel.shape[:-1])
        if self._num is None or tuple(self._num.shape) != shape or self._num.dtype != vel.dtype:
            self._num = torch.zeros(shape, dtype=vel.dtype, device=vel.device)
            self._den = torch.zeros_like(self._num)
            self._v = self._t = self._n = None
        assert self._den is not None
        t = state.t_s.to(vel.dtype).view(-1, 1).expand(shape)
        if self._v is not None and self._t is not None and self._n is not None:
            dt = t - self._t
            restart = dt < 0.0
            self._num = torch.where(restart, 0.0, self._num)
            self._den = torch.where(restart, 0.0, self._den)
            v_mid = 0.5 * (vel + self._v)
            speed2 = (v_mid * v_mid).sum(-1)
            thrust = GRAVITY_M_S2 * self._n.unsqueeze(-1) * body_z_of(state.p_rpy)
            thrust[..., 2] -= GRAVITY_M_S2
            # Where the thrust alone would end the step near v_max, a speed clip could act:
            # judged on the prediction, not the outcome, so the noise does not pick samples.
            reach = torch.linalg.vector_norm(self._v + thrust * dt.unsqueeze(-1), dim=-1)
            ok = (
                (dt > 1e-6)
                & (dt <= MAX_SAMPLE_DT_S)
                & (reach < (1.0 - CLIP_MARGIN) * self.limits.v_max_m_s)
                & (speed2 > 1e-6)
            )
            dt_safe = torch.where(ok, dt, 1.0)
            acc = (vel - self._v) / dt_safe.unsqueeze(-1)
            # The shortfall along the velocity: k |v|^2 if the drag is k |v| v.
            short = -((acc - thrust) * v_mid).sum(-1) / speed2.clamp_min(1e-6).sqrt()
            fade = torch.where(ok, torch.exp(-dt_safe / self.memory_s), 1.0)
            x = torch.where(ok, speed2, 0.0)
            self._num = fade * self._num + x * torch.where(ok, short, 0.0)
            self._den = fade * self._den + x * x
        self._v, self._t = vel.clone(), t.clone()
        k = self.k_1_m
        assert k is not None
        speed = torch.linalg.vector_norm(vel, dim=-1, keepdim=True)
        return k.unsqueeze(-1) * speed * vel

    def commanded(self, action: torch.Tensor) -> None:
        """Record the load factor just commanded (``action[..., 2]``, clamped as flown)."""
        self._n = action[..., 2].clamp(0.0, self.limits.n_max).to(self._num_dtype()).clone()

    def _num_dtype(self) -> torch.dtype:
        return self._num.dtype if self._num is not None else torch.float32


def nearest_evader(state: TeamState) -> tuple[torch.Tensor, torch.Tensor]:
    """Index ``(B, Np)`` and distance ``(B, Np)`` of each pursuer's nearest active evader.

    Distances to inactive (captured) evaders are infinite; with no active evader the
    index is 0 and the distance infinite.
    """
    dist = (state.p_pos.unsqueeze(2) - state.e_pos.unsqueeze(1)).norm(dim=-1)  # (B, Np, Ne)
    dist = torch.where(state.e_active.unsqueeze(1), dist, torch.full_like(dist, math.inf))
    d, idx = dist.min(dim=-1)
    return idx, d


class HeuristicPursuer:
    """Pure pursuit of the nearest evader at full speed.

    ``drag_ff``: cancel the drag a :class:`DragObserver` fits online (default), or fly the
    plain proportional loop (False). With it the pursuer keeps state between calls (the
    fit); a call at the same ``t_s`` as the last one gives the same action. Whatever
    changes its actions before they fly (the bridge's safety layer, a vehicle's tilt
    clip) tells ``drag.commanded`` what flew, so the fit compares what flew.
    """

    name = "heuristic"

    def __init__(
        self,
        scenario: Scenario,
        *,
        gain_1_s: float = HEURISTIC_GAIN_1_S,
        drag_ff: bool = True,
    ) -> None:
        self.limits = limits_of(scenario.pursuer)
        self.gain_1_s = gain_1_s
        self.drag = DragObserver(self.limits) if drag_ff else None

    def act(self, state: TeamState) -> torch.Tensor:
        idx, _ = nearest_evader(state)
        target = torch.gather(state.e_pos, 1, idx.unsqueeze(-1).expand(-1, -1, 3))
        los = target - state.p_pos
        los = los / torch.linalg.vector_norm(los, dim=-1, keepdim=True).clamp_min(1e-9)
        v_des = self.limits.v_max_m_s * los
        if self.drag is None:
            return velocity_to_action(
                state.p_vel, v_des, self.gain_1_s, self.limits, vertical_priority=True
            )
        # The loop's acceleration gain (v_des - v) plus k |v| v, as a velocity target.
        v_des = v_des + self.drag.observe(state) / self.gain_1_s
        action = velocity_to_action(
            state.p_vel, v_des, self.gain_1_s, self.limits, vertical_priority=True
        )
        self.drag.commanded(action)
        return action


def lead_time_s(r: torch.Tensor, v_e: torch.Tensor, v_p: float, horizon_s: float) -> torch.Tensor:
    """Time to go ``(...)`` of lead pursuit: the positive root of ``|r + v_e t| = v_p t``
    (``r``: evader minus pursuer), the straight-line time where there is none, at most
    ``horizon_s``."""
    a = (v_e * v_e).sum(-1) - v_p * v_p
    b = 2.0 * (r * v_e).sum(-1)
    c = (r * r).sum(-1)
    disc = (b * b - 4.0 * a * c).clamp_min(0.0)
    # a < 0 when the pursuer is faster: the positive root is (-b - sqrt(disc)) / (2a).
    t = torch.where(a < -1e-6, (-b - disc.sqrt()) / (2.0 * a).clamp(max=-1e-6), c.sqrt() / v_p)
    return t.clamp(0.0, horizon_s)


class InterceptPursuer:
    """A stronger scripted reference: lead pursuit of the nearest evader.

    Each pursuer flies at full speed toward the point where it would meet its nearest
    evader if that evader kept its velocity (:func:`lead_time_s`, time-to-go capped at
    ``horizon_s``). Not the paper's
    baseline: it is shipped to show how much a policy that uses the evaders' velocities
    can gain over pure pursuit in the frozen world, before any learning.
    """

    name = "intercept"

    def __init__(
        self, scenario: Scenario, *, gain_1_s: float = HEURISTIC_GAIN_1_S, horizon_s: float = 8.0
    ) -> None:
        self.limits = limits_of(scenario.pursuer)
        self.gain_1_s = gain_1_s
        self.horizon_s = horizon_s

    def act(self, state: TeamState) -> torch.Tensor:
        idx, _ = nearest_evader(state)
        gather = idx.unsqueeze(-1).expand(-1, -1, 3)
        e_pos = torch.gather(state.e_pos, 1, gather)
        e_vel = torch.gather(state.e_vel, 1, gather)
        r = e_pos - state.p_pos
        v_p = self.limits.v_max_m_s
        tau = lead_time_s(r, e_vel, v_p, self.horizon_s)
        aim = r + e_vel * tau.unsqueeze(-1)
        aim = aim / torch.linalg.vector_norm(aim, dim=-1, keepdim=True).clamp_min(1e-9)
        return velocity_to_action(
            state.p_vel, v_p * aim, self.gain_1_s, self.limits, vertical_priority=True
        )
