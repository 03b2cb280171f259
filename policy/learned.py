"""A :class:`~policy.base.Policy` flying a trained checkpoint (BRNN or MADDPG actor).

The observation is built with the constants stored in the checkpoint, not the
scenario's, so the network reads the features it was trained on. Compatibility with
the scenario it is asked to fly is checked at load time: the action limits must be the
scenario's pursuer limits, and a MADDPG actor (one network per agent) needs exactly the
team size it was trained with; a BRNN actor flies any team size.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any, cast

import numpy as np
import torch
from torch import nn

from policy.action_head import unit_to_action
from policy.batch1 import Batch1Actor, observations_np, unit_to_action_np
from policy.checkpoint import Checkpoint, read_checkpoint
from policy.ddpg import Algo, make_networks
from policy.errors import CheckpointIncompatible
from policy.memory import VelocityMemory
from policy.obs import ObsSpec, build_observations
from swarmcore.scenario import Scenario
from swarmcore.world import TeamState, limits_of

__all__ = ["LearnedPolicy", "action_meta", "load_policy", "shipped_checkpoint"]


def action_meta(scenario: Scenario, head: str) -> dict[str, Any]:
    """The action section of a checkpoint's metadata for ``scenario``'s pursuers."""
    lim = limits_of(scenario.pursuer)
    b = lim.bounds
    return {
        "head": head,
        "low": b.low(),
        "high": b.high(),
        "n_max": lim.n_max,
        "tilt_max_rad": lim.tilt_max_rad,
    }


class LearnedPolicy:
    """Deterministic actor of a checkpoint: ``act(TeamState) -> (B, Np, 3)`` physical actions.

    A BRNN actor flies one team (batch 1, the bridge's tick) through
    :mod:`policy.batch1`, the same observation, network and head in numpy (torch's
    per-op dispatch is most of their time at that size); batches, and every policy with
    :attr:`batch1` False, take the torch path (training, evaluation, the reference).
    """

    #: False: batch 1 through torch too (the benches' same-run baseline, the tests' reference)
    batch1: bool = True

    def __init__(self, ckpt: Checkpoint, scenario: Scenario, *, name: str | None = None) -> None:
        meta = ckpt.meta
        self.meta = meta
        self.algo = str(meta["algo"])
        self.name = name or f"{self.algo}:{Path(ckpt.source).name}"
        #: the checkpoint file's sha256 (None: built in memory), what results record
        self.sha256: str | None = ckpt.sha256 or None
        try:
            self.spec = ObsSpec.from_meta(meta["observation"])
            arch = meta["architecture"]
            n_agents = int(meta["teams"]["pursuers"])
            if self.algo not in ("brnn", "maddpg"):
                raise ValueError(f"unknown algo {self.algo!r}")
            actor, _ = make_networks(
                cast(Algo, self.algo), n_agents, int(arch["n_features"]), int(arch["hidden"])
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise CheckpointIncompatible(
                ckpt.source, f"metadata does not describe a known network ({exc})"
            ) from exc
        if self.spec.n_features != int(arch["n_features"]):
            raise CheckpointIncompatible(
                ckpt.source, "observation layout and network input size differ"
            )
        self._check_scenario(ckpt.source, scenario, n_agents)
        try:
            actor.load_state_dict(ckpt.group("actor"), strict=True)
        except RuntimeError as exc:
            first = str(exc).splitlines()[0] if str(exc) else "shape mismatch"
            raise CheckpointIncompatible(
                ckpt.source, f"actor weights do not fit the architecture: {first}"
            ) from exc
        self.actor: nn.Module = actor.eval().requires_grad_(False)
        self.head = meta["action"]["head"]
        self.limits = limits_of(scenario.pursuer)
        self.n_pursuers = n_agents
        self._batch1 = Batch1Actor(self.actor) if self.algo == "brnn" else None
        #: the evaders' averaged velocity when the observation reads it (policy.memory):
        #: this policy's state across calls, restarted by a row whose time goes back
        self.memory = VelocityMemory(self.spec)

    def _check_scenario(self, source: str, scenario: Scenario, n_agents: int) -> None:
        act = self.meta["action"]
        lim = limits_of(scenario.pursuer)
        if act.get("head") not in ("thrust", "angles"):
            raise CheckpointIncompatible(source, f"unknown action head {act.get('head')!r}")
        if not (
            math.isclose(act["n_max"], lim.n_max)
            and math.isclose(act["tilt_max_rad"], lim.tilt_max_rad)
        ):
            raise CheckpointIncompatible(
                source,
                f"trained for pursuers with n_max {act['n_max']} and tilt "
                f"{act['tilt_max_rad']:.3f} rad; "
                f"{scenario.name} flies n_max {lim.n_max}, tilt {lim.tilt_max_rad:.3f} rad",
            )
        if self.algo == "maddpg" and scenario.n_pursuers != n_agents:
            raise CheckpointIncompatible(
                source, f"a MADDPG actor for {n_agents} pursuers cannot fly {scenario.n_pursuers}"
            )

    def act(self, state: TeamState) -> torch.Tensor:
        state = self.memory(state)
        if self.batch1 and self._batch1 is not None and state.p_pos.shape[0] == 1:
            return self._act_batch1(state)
        with torch.inference_mode():
            obs = build_observations(state, self.spec)
            unit = self.actor(obs.to(torch.float32))
            return unit_to_action(unit, self.limits, self.head).to(state.p_pos.dtype)

    def _act_batch1(self, state: TeamState) -> torch.Tensor:
        def f64(t: torch.Tensor) -> np.ndarray:
            return t.detach().numpy()[0].astype(np.float64)  # numpy's indexing is cheaper

        assert self._batch1 is not None
        obs = observations_np(
            f64(state.p_pos),
            f64(state.p_vel),
            f64(state.p_rpy),
            state.p_active.numpy()[0],
            f64(state.e_pos),
            f64(state.e_vel),
            state.e_active.numpy()[0],
            self.spec,
            None if state.e_vel_avg is None else f64(state.e_vel_avg),
        )
        act = unit_to_action_np(self._batch1(obs), self.limits, self.head)
        return torch.from_numpy(act[None]).to(state.p_pos.dtype)


def load_policy(
    src: str | Path | bytes, scenario: Scenario, *, name: str | None = None
) -> LearnedPolicy:
    """Read, validate and wrap a checkpoint for ``scenario`` (``name``: the policy's label)."""
    return LearnedPolicy(read_checkpoint(src), scenario, name=name)


def shipped_checkpoint(algo: str, scenario_name: str) -> Path | None:
    """``policy/checkpoints/<algo>-<scenario>.safetensors`` if it is shipped."""
    path = Path(__file__).resolve().parent / "checkpoints" / f"{algo}-{scenario_name}.safetensors"
    return path if path.is_file() else None
