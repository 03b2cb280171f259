"""Domain randomisation of the pursuers' dynamics and of what the policy observes.

``RandomizationConfig`` holds one ``[low, high]`` range per perturbation; the world
draws one value per episode from each range (uniformly) when the episode is deployed,
from its own generator (seeded by the world's seed, so the deployments and the process
noise stay those of the same seed without randomisation, and every policy meets the
same draws):

- ``v_max_scale``: the pursuers' top speed, times ``v_max_m_s`` (a drag or a motor limit
  the model did not have);
- ``attitude_tau_scale``: their attitude and yaw lag, times ``attitude_tau_s``;
- ``thrust_scale``: the thrust mapping's error: the load factor achieved is the one
  commanded times this (clamped to ``n_max``): a wrong hover thrust, a heavier payload;
- ``latency_s``: control latency; a command takes effect ``round(latency_s / dt_s)``
  world steps after it was given (the world holds the commands in flight);
- ``obs_pos_sigma_m`` / ``obs_vel_sigma_m_s``: Gaussian noise on every observed
  position and velocity (pursuers and evaders; fresh at every step);
- ``dropout_prob``: per step and vehicle, the probability that its telemetry does not
  arrive: the policy sees the vehicle's last observed state again (stale).

The evaders' dynamics and the capture and escape rules use the true state: only the
pursuers' vehicles and the policy's view are perturbed.
"""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field, model_validator

__all__ = ["RandomizationConfig"]

#: Bounds that every range of a field must lie within (a physical sanity check).
_BOUNDS: dict[str, tuple[float, float]] = {
    "v_max_scale": (0.1, 3.0),
    "attitude_tau_scale": (0.1, 10.0),
    "thrust_scale": (0.3, 3.0),
    "latency_s": (0.0, 2.0),
    "obs_pos_sigma_m": (0.0, 100.0),
    "obs_vel_sigma_m_s": (0.0, 20.0),
    "dropout_prob": (0.0, 0.95),
}


class RandomizationConfig(BaseModel):
    """Per-episode ranges ``[low, high]`` of the perturbations (defaults: ``eval
    --dynamics randomized``); a range with ``low == high`` is a fixed value."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    v_max_scale: tuple[float, float] = Field((0.85, 1.15), description="x pursuer v_max_m_s")
    attitude_tau_scale: tuple[float, float] = Field((0.5, 2.0), description="x attitude_tau_s")
    thrust_scale: tuple[float, float] = Field((0.8, 1.2), description="achieved / commanded")
    latency_s: tuple[float, float] = Field((0.0, 0.2), description="control latency [s]")
    obs_pos_sigma_m: tuple[float, float] = Field((0.0, 3.0), description="position noise std")
    obs_vel_sigma_m_s: tuple[float, float] = Field((0.0, 0.5), description="velocity noise std")
    dropout_prob: tuple[float, float] = Field((0.0, 0.2), description="stale telemetry per step")

    @model_validator(mode="after")
    def _ranges(self) -> RandomizationConfig:
        for name, (lo_b, hi_b) in _BOUNDS.items():
            lo, hi = getattr(self, name)
            if lo > hi:
                raise ValueError(f"{name}: low ({lo}) is above high ({hi})")
            if lo < lo_b or hi > hi_b:
                raise ValueError(f"{name}: [{lo}, {hi}] is outside [{lo_b}, {hi_b}]")
        return self

    def max_delay_steps(self, dt_s: float) -> int:
        return round(self.latency_s[1] / dt_s)
