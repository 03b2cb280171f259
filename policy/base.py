"""The one contract every pursuer policy meets, in training, evaluation and flight."""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import torch

from swarmcore.world import TeamState

__all__ = ["Policy"]


@runtime_checkable
class Policy(Protocol):
    """Maps a batched team state to physical pursuer actions.

    ``act`` takes a :class:`~swarmcore.world.TeamState` with a leading batch dimension
    and returns ``(B, Np, 3)`` actions ``(a_theta_rad, a_psi_rad, a_n)``. Rows of
    inactive pursuers are ignored by the caller. ``act`` must not keep autograd state
    (callers run it under ``torch.inference_mode``) and must not draw from the global RNG.
    """

    name: str

    def act(self, state: TeamState) -> torch.Tensor: ...
