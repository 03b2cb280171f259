"""A memory of each evader's course: its observed velocity averaged over time (issue 12).

The BRNN's observation is of one step (``policy.obs``), and a policy without memory cannot
tell the zigzag evader's leg from its course: against it on 5v2 the BRNN without one
captured 53.5 %, where lead pursuit on an 8 s average of the evader's velocity gets 90.5 %
(``scripts/velocity_memory.py``), and the BRNN shipped with one 79.5 % (RESULTS.md). An
observation with ``ObsSpec.vel_memory_s`` > 0 reads, beside the instantaneous velocity,
that average:

    avg <- avg + (1 - exp(-dt / tau)) (v - avg),   dt: the state's time since the last call

:class:`VelocityMemory` keeps it on the policy's side, one per flight (a
:class:`~policy.learned.LearnedPolicy`, an ES or probe loop), and hands the observation
builder a :class:`~swarmcore.world.TeamState` with ``e_vel_avg`` filled. Neither the
world nor the bridge knows of it, so the same code averages in training, evaluation and
flight. The time step comes from the states' own clock (``t_s``), so a bridge ticking at
another rate than the world's step, or missing a tick, averages over the same seconds.
An episode (a row) restarts its average when its time does not move forward (a new
episode at ``t_s`` 0, a first call, a hot-swapped policy's first tick).

:func:`widen_checkpoint` gives a checkpoint trained without the memory the memory's
inputs, with zero weights: the widened policy flies as the original (the new columns add
nothing but the order of float32 sums) until training moves them, which is how an ES
fine-tune starts from a shipped policy (``ESConfig.vel_memory_s``).
"""

from __future__ import annotations

import json
import math
from dataclasses import replace
from typing import Any, cast

import numpy as np
import torch

from policy.checkpoint import Checkpoint
from policy.ddpg import Algo, make_networks
from policy.errors import CheckpointIncompatible
from policy.obs import ObsSpec
from swarmcore.world import TeamState

__all__ = ["VelocityMemory", "widen_checkpoint"]


class VelocityMemory:
    """Fills ``TeamState.e_vel_avg`` for an :class:`ObsSpec` that reads it (identity if not).

    Call it once per step with that step's state (the batch's rows are its episodes; the
    batch may change size, which restarts every row)."""

    def __init__(self, spec: ObsSpec | float) -> None:
        tau = spec.vel_memory_s if isinstance(spec, ObsSpec) else float(spec)
        if not (math.isfinite(tau) and tau >= 0):
            raise ValueError(f"velocity memory {tau}: a time constant >= 0 s")
        self.tau_s = tau
        self.avg: torch.Tensor | None = None
        self.t_s: torch.Tensor | None = None

    def __call__(self, state: TeamState) -> TeamState:
        if self.tau_s == 0:
            return state
        vel, avg, last = state.e_vel, self.avg, self.t_s
        if avg is not None and (avg.shape != vel.shape or avg.dtype != vel.dtype):
            avg = last = None  # another batch: every row restarts
        if vel.shape[0] == 1 and vel.device.type == "cpu":
            return self._one(state, avg, last)
        t = state.t_s.to(torch.float64)
        if avg is None or last is None:
            avg = vel.clone()
        else:
            dt = t - last  # (B,); <= 0: a new episode in this row
            alpha = (-torch.expm1(-dt.clamp_min(0.0) / self.tau_s)).to(vel.dtype)
            alpha = torch.where(dt > 0, alpha, torch.ones_like(alpha))
            avg = avg + alpha.view(-1, 1, 1) * (vel - avg)
        self.avg, self.t_s = avg, t
        return replace(state, e_vel_avg=avg)

    def _one(
        self, state: TeamState, avg: torch.Tensor | None, last: torch.Tensor | None
    ) -> TeamState:
        """Batch 1 (the bridge's tick) in numpy: the same float32 arithmetic, without
        torch's per-op cost (some 45 us a tick, against a 1.5 ms budget)."""
        vel = state.e_vel.numpy()
        t = float(state.t_s.numpy()[0])
        dt = 0.0 if avg is None or last is None else t - float(last.numpy()[0])
        if avg is None or dt <= 0:
            new = vel.copy()
        else:
            old = avg.numpy()
            new = old + vel.dtype.type(-math.expm1(-dt / self.tau_s)) * (vel - old)
        self.avg = torch.from_numpy(new)
        self.t_s = torch.from_numpy(np.array([t]))
        return replace(state, e_vel_avg=self.avg)


def widen_checkpoint(
    ckpt: Checkpoint, vel_memory_s: float
) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    """``ckpt``'s actor with the velocity memory's inputs added at zero weight.

    Returns the tensors and metadata of the widened checkpoint (for
    :func:`policy.checkpoint.write_checkpoint`); a checkpoint that has the memory
    already is returned as it is when its time constant is ``vel_memory_s`` and refused
    otherwise. Only input layers change: every actor tensor whose shape differs between
    the two input sizes must differ in one dimension, the input's (the last of a
    ``Linear`` weight, the middle of MADDPG's stacked per-agent weights), and takes its
    old columns there by feature name (the new ones zero)."""
    if not (math.isfinite(vel_memory_s) and vel_memory_s > 0):
        raise ValueError(f"vel_memory_s {vel_memory_s}: a time constant > 0 s")
    meta = json.loads(json.dumps(ckpt.meta))  # a deep copy
    try:
        old = ObsSpec.from_meta(meta["observation"])
        algo = cast(Algo, str(meta["algo"]))
        n_agents, hidden = int(meta["teams"]["pursuers"]), int(meta["architecture"]["hidden"])
    except (KeyError, TypeError, ValueError) as exc:
        raise CheckpointIncompatible(
            ckpt.source, f"metadata does not describe a network ({exc})"
        ) from exc
    if old.vel_memory_s > 0:
        if math.isclose(old.vel_memory_s, vel_memory_s):
            return dict(ckpt.tensors), meta
        raise CheckpointIncompatible(
            ckpt.source,
            f"its observation has a {old.vel_memory_s:g} s velocity memory, not {vel_memory_s:g} s",
        )
    new = replace(old, vel_memory_s=vel_memory_s)
    columns = torch.tensor([new.feature_names().index(n) for n in old.feature_names()])
    actor, _ = make_networks(algo, n_agents, new.n_features, hidden)
    shapes = {k: v.shape for k, v in actor.state_dict().items()}
    tensors = dict(ckpt.tensors)
    for key, shape in shapes.items():
        src = tensors.get(f"actor.{key}")
        if src is None:
            raise CheckpointIncompatible(ckpt.source, f"no actor tensor {key!r}")
        if src.shape == shape:
            continue
        dims = [d for d, (a, b) in enumerate(zip(src.shape, shape, strict=False)) if a != b]
        if (
            len(src.shape) != len(shape)
            or len(dims) != 1
            or (src.shape[dims[0]], shape[dims[0]]) != (old.n_features, new.n_features)
        ):
            raise CheckpointIncompatible(
                ckpt.source,
                f"actor tensor {key!r} {tuple(src.shape)}: not an input layer of "
                f"{old.n_features} features",
            )
        tensors[f"actor.{key}"] = src.new_zeros(shape).index_copy_(dims[0], columns, src)
    meta["observation"] = new.to_meta()
    meta["architecture"] = {**meta["architecture"], "n_features": new.n_features}
    return tensors, meta
