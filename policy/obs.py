"""The pursuers' observation (paper §2.3.1, Fig. 3): one builder for training and flight.

``build_observations(state, spec)`` turns a batched :class:`~swarmcore.world.TeamState`
into ``(B, Np, F)`` features; the training env and the live bridge call this one
function, and every checkpoint stores the layout (``ObsSpec.feature_names``) and the
normalising constants, so a policy meets in flight the features it was trained on.

Per pursuer, in the world ENU frame (the action's azimuth is an ENU angle, so the
features are not rotated into the body frame):

- self: position, roll, pitch, velocity, radial distance from the arena centre and an
  ``active`` flag;
- allies, nearest first, ``n_ally_slots`` slots: relative position and distance,
  relative velocity, a ``present`` flag;
- evaders, nearest first, ``n_evader_slots`` slots: relative position and distance,
  unit line of sight, a close-range feature, relative velocity, the evader's own radial
  distance (how near it is to escaping), a ``present`` flag; with a velocity memory
  (``ObsSpec.vel_memory_s`` > 0) also the evader's *averaged* velocity relative to
  self (``mdvx``, ``mdvy``, ``mdvz``, after ``present``), which the state must carry
  (:class:`policy.memory.VelocityMemory` fills ``TeamState.e_vel_avg``). Without one
  (every checkpoint before it, whose metadata lacks the field) the layout is unchanged.

Normalisation (a decision; the paper divides relative positions by the capture radius,
which makes features of order 50 in a 1200 m arena and saturates a network): positions
and distances by the arena radius, altitude about the middle of the altitude band by
half the band, velocities by the pursuer's ``v_max``, angles by π/2. The close-range
feature ``exp(-d / near_scale_m)`` with ``near_scale_m`` = 4 capture radii resolves
the last hundred metres that the arena scale compresses. Relative vectors are
*other minus self* ("where is it from me").

Masking: an inactive pursuer's own row is all zeros (its ``active`` flag is 0); an
inactive ally and a captured evader fill their slot with zeros and ``present`` = 0 and
sort after every present one. Slots beyond the team (a lost pursuer, a smaller team
than the one trained on) are zeros too, so a network trained on ``Np`` pursuers reads a
team of fewer.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

import torch

from swarmcore.scenario import Scenario
from swarmcore.world import TeamState

__all__ = [
    "ALLY_FEATURES",
    "EVADER_FEATURES",
    "EVADER_MEMORY_FEATURES",
    "SELF_FEATURES",
    "ObsSpec",
    "build_observations",
]

SELF_FEATURES = ("x", "y", "z", "roll", "pitch", "vx", "vy", "vz", "r", "active")
ALLY_FEATURES = ("dx", "dy", "dz", "d", "dvx", "dvy", "dvz", "present")
EVADER_FEATURES = (
    "dx",
    "dy",
    "dz",
    "d",
    "ux",
    "uy",
    "uz",
    "near",
    "dvx",
    "dvy",
    "dvz",
    "r",
    "present",
)
#: An evader slot's features after ``present`` when the observation has a velocity memory.
EVADER_MEMORY_FEATURES = ("mdvx", "mdvy", "mdvz")


@dataclass(frozen=True)
class ObsSpec:
    """Layout and normalising constants of the observation; stored in every checkpoint."""

    n_ally_slots: int
    n_evader_slots: int
    pos_scale_m: float
    alt_mid_m: float
    alt_half_m: float
    vel_scale_m_s: float
    near_scale_m: float
    angle_scale_rad: float = math.pi / 2
    #: time constant of the evaders' averaged velocity (s); 0: no memory, the old layout
    vel_memory_s: float = 0.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.vel_memory_s) and self.vel_memory_s >= 0):
            raise ValueError(f"vel_memory_s {self.vel_memory_s}: a time constant >= 0 s")

    @classmethod
    def from_scenario(cls, scenario: Scenario) -> ObsSpec:
        arena = scenario.arena
        return cls(
            n_ally_slots=scenario.n_pursuers - 1,
            n_evader_slots=scenario.n_evaders,
            pos_scale_m=arena.radius_m,
            alt_mid_m=0.5 * (arena.alt_min_m + arena.alt_max_m),
            alt_half_m=0.5 * (arena.alt_max_m - arena.alt_min_m),
            vel_scale_m_s=scenario.pursuer.v_max_m_s,
            near_scale_m=4.0 * scenario.capture.radius_m,
        )

    @property
    def evader_features(self) -> tuple[str, ...]:
        """One evader slot's features, in order."""
        return EVADER_FEATURES + (EVADER_MEMORY_FEATURES if self.vel_memory_s > 0 else ())

    @property
    def n_features(self) -> int:
        return (
            len(SELF_FEATURES)
            + self.n_ally_slots * len(ALLY_FEATURES)
            + self.n_evader_slots * len(self.evader_features)
        )

    def feature_names(self) -> list[str]:
        names = [f"self.{f}" for f in SELF_FEATURES]
        for k in range(self.n_ally_slots):
            names += [f"ally{k}.{f}" for f in ALLY_FEATURES]
        for k in range(self.n_evader_slots):
            names += [f"evader{k}.{f}" for f in self.evader_features]
        return names

    def to_meta(self) -> dict[str, Any]:
        return {**asdict(self), "feature_names": self.feature_names()}

    @classmethod
    def from_meta(cls, meta: dict[str, Any]) -> ObsSpec:
        fields = {k: v for k, v in meta.items() if k != "feature_names"}
        spec = cls(**fields)
        if meta.get("feature_names", spec.feature_names()) != spec.feature_names():
            raise ValueError("the stored feature names do not match this code's layout")
        return spec


def _sorted_slots(
    rel_pos: torch.Tensor, rel_vel: torch.Tensor, present: torch.Tensor, n_slots: int
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Sort ``(B, Np, M, .)`` others nearest first (absent last) and keep ``n_slots``.

    Returns relative positions, velocities (``rel_vel``'s width: the instantaneous ones,
    then any averaged ones), distances and presence, each padded with zeros (absent) to
    ``n_slots`` along dim 2.
    """
    dist = rel_pos.norm(dim=-1)
    key = torch.where(present, dist, torch.full_like(dist, math.inf))
    order = torch.argsort(key, dim=-1, stable=True)[..., :n_slots]
    pos = torch.gather(rel_pos, 2, order.unsqueeze(-1).expand(-1, -1, -1, 3))
    vel = torch.gather(rel_vel, 2, order.unsqueeze(-1).expand(-1, -1, -1, rel_vel.shape[-1]))
    d = torch.gather(dist, 2, order)
    pres = torch.gather(present, 2, order)
    missing = n_slots - order.shape[-1]
    if missing > 0:
        b, n = rel_pos.shape[:2]
        pos = torch.cat((pos, pos.new_zeros(b, n, missing, 3)), dim=2)
        vel = torch.cat((vel, vel.new_zeros(b, n, missing, vel.shape[-1])), dim=2)
        d = torch.cat((d, d.new_zeros(b, n, missing)), dim=2)
        pres = torch.cat((pres, pres.new_zeros(b, n, missing)), dim=2)
    return pos, vel, d, pres


def build_observations(state: TeamState, spec: ObsSpec | Scenario) -> torch.Tensor:
    """Observations ``(B, Np, spec.n_features)`` of every pursuer (layout in the module doc)."""
    if isinstance(spec, Scenario):
        spec = ObsSpec.from_scenario(spec)
    p_pos, p_vel = state.p_pos, state.p_vel
    b, n_p = p_pos.shape[:2]
    dtype = p_pos.dtype
    pos_s, vel_s = spec.pos_scale_m, spec.vel_scale_m_s
    active = state.p_active

    # Self.
    z = (p_pos[..., 2:3] - spec.alt_mid_m) / spec.alt_half_m
    radial = p_pos[..., :2].norm(dim=-1, keepdim=True) / pos_s
    own = torch.cat(
        (
            p_pos[..., :2] / pos_s,
            z,
            state.p_rpy[..., :2] / spec.angle_scale_rad,
            p_vel / vel_s,
            radial,
            torch.ones_like(radial),
        ),
        dim=-1,
    )

    # Allies: every other active pursuer.
    rel_p = p_pos.unsqueeze(1) - p_pos.unsqueeze(2)  # (B, i, j, 3): j relative to i
    rel_v = p_vel.unsqueeze(1) - p_vel.unsqueeze(2)
    not_self = ~torch.eye(n_p, dtype=torch.bool, device=p_pos.device)
    ally_ok = active.unsqueeze(1) & not_self.unsqueeze(0)
    a_pos, a_vel, a_d, a_pres = _sorted_slots(rel_p, rel_v, ally_ok, spec.n_ally_slots)
    a_pf = a_pres.to(dtype).unsqueeze(-1)
    allies = torch.cat((a_pos / pos_s, a_d.unsqueeze(-1) / pos_s, a_vel / vel_s), dim=-1)
    allies = torch.cat((allies * a_pf, a_pf), dim=-1).flatten(2)

    # Evaders: every active one, nearest first.
    rel_e = state.e_pos.unsqueeze(1) - p_pos.unsqueeze(2)  # (B, Np, Ne, 3)
    rel_ev = state.e_vel.unsqueeze(1) - p_vel.unsqueeze(2)
    memory = spec.vel_memory_s > 0
    if memory:
        if state.e_vel_avg is None:
            raise ValueError(
                f"this observation reads the evaders' velocity averaged over "
                f"{spec.vel_memory_s:g} s, and the state has none: pass it through "
                "policy.memory.VelocityMemory"
            )
        rel_avg = state.e_vel_avg.unsqueeze(1) - p_vel.unsqueeze(2)
        rel_ev = torch.cat((rel_ev, rel_avg), dim=-1)
    e_ok = state.e_active.unsqueeze(1).expand(b, n_p, -1)
    e_pos_rel, e_vel_rel, e_d, e_pres = _sorted_slots(rel_e, rel_ev, e_ok, spec.n_evader_slots)
    abs_e = e_pos_rel + p_pos.unsqueeze(2)  # the evader's own position, for its radial
    e_r = abs_e[..., :2].norm(dim=-1, keepdim=True) / pos_s
    e_dd = e_d.unsqueeze(-1)
    e_pf = e_pres.to(dtype).unsqueeze(-1)
    evaders = torch.cat(
        (
            e_pos_rel / pos_s,
            e_dd / pos_s,
            e_pos_rel / e_dd.clamp_min(1e-6),
            torch.exp(-e_dd / spec.near_scale_m),
            e_vel_rel[..., :3] / vel_s,
            e_r,
        ),
        dim=-1,
    )
    parts = [evaders * e_pf, e_pf]
    if memory:
        parts.append(e_vel_rel[..., 3:] * (e_pf / vel_s))
    evaders = torch.cat(parts, dim=-1).flatten(2)

    obs = torch.cat((own, allies, evaders), dim=-1)
    return obs * active.to(dtype).unsqueeze(-1)
