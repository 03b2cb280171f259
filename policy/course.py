"""A scripted reference that reads each evader's course: ``course`` (issue 12).

Against the zigzag evader the one-step pursuers fail in a way the reach bound says no
pursuer must (``scripts/reach_bound.py``: 100 % of 5v2's matrix episodes are reachable,
the rule-based pursuer captures 83.5 %, lead pursuit 81 %). Each pursuer of
:class:`CoursePursuer`:

1. **reads the course**, not the leg: the evader's velocity averaged over
   ``memory_s`` (:class:`policy.memory.VelocityMemory`, the BRNN's memory, with a longer
   time constant: 24 s leaves less of the legs in the average than the BRNN's 8 s; on
   5v2's zigzag 8 s gives 93.5 %, 16 s 95 %, 24 s 96 %), whose direction is the course to
   the exit and whose speed is the speed along it;
2. **is assigned** an evader so that every evader gets ``capture.count`` pursuers: of every
   assignment of the active pursuers to the active evaders (``Ne ** Np`` of them, 32 on
   5v2), the one whose slowest evader is covered soonest, where an evader is covered when
   its ``count``-th assigned pursuer reaches it (lead pursuit's time to go on the averaged
   velocity, within ``horizon_s``), ties broken by the total; a lost pursuer counts for
   nothing, and a team too small to cover every evader still covers as many as it can;
3. **flies lead pursuit on the course** to its evader at full speed, and within
   ``terminal_m`` of it **tracks** it: the evader's instantaneous velocity plus
   ``track_gain_1_s`` times the offset (a velocity match, capped at ``v_max``), so that
   ``count`` pursuers stay within the capture radius together instead of passing
   through.

It is the privileged teacher of :mod:`policy.distill` on the zigzag evader, not a
competitor of the learned policies against the threat evader: on 5v2 (200 episodes of the
matrix, seed 0) it captures 96 % of the zigzag evaders at 52.5 s (the BRNN shipped before
it 79.5 %, lead pursuit 81 %; the reach bound 100 %) and 91.5 % on 3v1-triangle (bound
96.5 %), but 98 % of 5v2's threat evaders at 63.1 s, where the BRNN catches all at 52 s.
Batched, no Python branch per episode; like ``intercept`` it has no drag feed-forward
(``policy.drag_comp`` compensates it).
"""

from __future__ import annotations

import itertools
import math

import torch

from policy.heuristic import HEURISTIC_GAIN_1_S, lead_time_s
from policy.memory import VelocityMemory
from swarmcore.kinematics import velocity_to_action
from swarmcore.scenario import Scenario
from swarmcore.world import TeamState, limits_of

__all__ = ["MAX_ASSIGNMENTS", "CoursePursuer"]

#: Assignments enumerated at most (``Ne ** Np``): 3^7 = 2187 for a 7v3 team; larger
#: teams fall back to each pursuer's soonest evader.
MAX_ASSIGNMENTS = 4096
_BIG_S = 1.0e5


class CoursePursuer:
    """Course-reading lead pursuit with assignment and terminal tracking (module doc).

    It keeps the velocity memory between calls (one per flight, as a learned policy's),
    restarted per row whose time does not move forward."""

    name = "course"

    def __init__(
        self,
        scenario: Scenario,
        *,
        memory_s: float = 24.0,
        horizon_s: float = 200.0,
        terminal_m: float = 80.0,
        track_gain_1_s: float = 0.5,
        gain_1_s: float = HEURISTIC_GAIN_1_S,
    ) -> None:
        for label, v in (
            ("memory_s", memory_s),
            ("horizon_s", horizon_s),
            ("terminal_m", terminal_m),
            ("track_gain_1_s", track_gain_1_s),
            ("gain_1_s", gain_1_s),
        ):
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"CoursePursuer {label} {v}: must be a positive number")
        self.limits = limits_of(scenario.pursuer)
        self.count = scenario.capture.count
        self.memory = VelocityMemory(memory_s)
        self.horizon_s = horizon_s
        self.terminal_m = terminal_m
        self.track_gain_1_s = track_gain_1_s
        self.gain_1_s = gain_1_s
        self._patterns: dict[tuple[int, int], torch.Tensor | None] = {}

    def _assignments(self, n_p: int, n_e: int) -> torch.Tensor | None:
        """Every assignment ``(K, Np)`` of ``n_p`` pursuers to ``n_e`` evaders (None: too
        many to enumerate)."""
        key = (n_p, n_e)
        if key not in self._patterns:
            k = n_e**n_p
            self._patterns[key] = (
                torch.tensor(list(itertools.product(range(n_e), repeat=n_p)), dtype=torch.long)
                if k <= MAX_ASSIGNMENTS
                else None
            )
        return self._patterns[key]

    def assign(self, state: TeamState, time_s: torch.Tensor) -> torch.Tensor:
        """Each pursuer's evader ``(B, Np)`` from the times to go ``(B, Np, Ne)``."""
        b, n_p, n_e = time_s.shape
        cost = torch.where(state.e_active.unsqueeze(1), time_s, torch.full_like(time_s, _BIG_S))
        patterns = self._assignments(n_p, n_e)
        if patterns is None or n_e == 1:
            return cost.argmin(-1)
        patterns = patterns.to(cost.device)
        # (B, K, Np): pursuer i's time to its evader under assignment k.
        per = cost.gather(2, patterns.T.unsqueeze(0).expand(b, -1, -1)).transpose(1, 2)
        worst = torch.zeros(per.shape[:2], dtype=per.dtype, device=per.device)
        for e in range(n_e):
            mine = (patterns == e).unsqueeze(0) & state.p_active.unsqueeze(1)  # (B, K, Np)
            t = torch.where(mine, per, torch.full_like(per, _BIG_S))
            nth = t.sort(dim=-1).values[..., min(self.count, n_p) - 1]
            worst = torch.maximum(worst, torch.where(state.e_active[:, e : e + 1], nth, 0.0))
        total = torch.where(state.p_active.unsqueeze(1), per, 0.0).clamp(max=_BIG_S).sum(-1)
        best = (worst + 1e-3 * total).argmin(-1)  # (B,)
        return patterns[best]

    def act(self, state: TeamState) -> torch.Tensor:
        avg = self.memory(state).e_vel_avg
        assert avg is not None
        v_p = self.limits.v_max_m_s
        r = state.e_pos.unsqueeze(1) - state.p_pos.unsqueeze(2)  # (B, Np, Ne, 3)
        course = avg.unsqueeze(1).expand_as(r)
        t_go = lead_time_s(r, course, v_p, self.horizon_s)
        idx = self.assign(state, t_go)
        g3 = idx[..., None, None].expand(-1, -1, 1, 3)
        r_i = r.gather(2, g3).squeeze(2)
        lead = r_i + course.gather(2, g3).squeeze(2) * t_go.gather(2, idx.unsqueeze(-1))
        v_lead = v_p * lead / torch.linalg.vector_norm(lead, dim=-1, keepdim=True).clamp_min(1e-9)
        e_vel = state.e_vel.gather(1, idx.unsqueeze(-1).expand(-1, -1, 3))
        v_track = e_vel + self.track_gain_1_s * r_i
        speed = torch.linalg.vector_norm(v_track, dim=-1, keepdim=True)
        v_track = v_track * (v_p / speed.clamp_min(1e-9)).clamp(max=1.0)
        near = torch.linalg.vector_norm(r_i, dim=-1, keepdim=True) < self.terminal_m
        v_des = torch.where(near, v_track, v_lead)
        return velocity_to_action(
            state.p_vel, v_des, self.gain_1_s, self.limits, vertical_priority=True
        )
