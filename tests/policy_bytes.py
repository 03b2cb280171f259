"""Small, real checkpoints as bytes, written the way ``policy/train.py`` writes them.

The hot-swap tests upload these: a tiny BRNN (or MADDPG) actor with seeded random
weights and the full ``swarmctl`` metadata, plus the knobs to break one thing at a time.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from typing import Any

import torch
from safetensors.torch import save as st_save

from policy.checkpoint import CHECKPOINT_FORMAT
from policy.ddpg import make_networks
from policy.learned import action_meta
from policy.obs import ObsSpec
from swarmcore.scenario import Scenario

__all__ = ["checkpoint_bytes", "checkpoint_meta", "raw_safetensors"]


def checkpoint_meta(scenario: Scenario, algo: str = "brnn", hidden: int = 8) -> dict[str, Any]:
    spec = ObsSpec.from_scenario(scenario)
    return {
        "format": CHECKPOINT_FORMAT,
        "algo": algo,
        "architecture": {"n_features": spec.n_features, "hidden": hidden},
        "observation": spec.to_meta(),
        "action": action_meta(scenario, "thrust"),
        "teams": {"pursuers": scenario.n_pursuers, "evaders": scenario.n_evaders},
        "scenario": {
            "name": scenario.name,
            "version": scenario.version,
            "dt_s": scenario.timing.dt_s,
        },
        "training": {"note": "test fixture"},
        "git_commit": "test",
        "evaluation": {},
    }


def raw_safetensors(tensors: dict[str, torch.Tensor], meta: Any) -> bytes:
    """``meta`` as given (a dict is JSON-encoded; a str goes in verbatim)."""
    text = meta if isinstance(meta, str) else json.dumps(meta, sort_keys=True)
    return st_save(tensors, metadata={"swarmctl": text})


def checkpoint_bytes(
    scenario: Scenario,
    *,
    algo: str = "brnn",
    hidden: int = 8,
    seed: int = 0,
    meta_edit: Callable[[dict[str, Any]], None] | None = None,
    tensor_edit: Callable[[dict[str, torch.Tensor]], None] | None = None,
) -> bytes:
    meta = checkpoint_meta(scenario, algo, hidden)
    torch.manual_seed(seed)
    actor, _ = make_networks(algo, scenario.n_pursuers, meta["architecture"]["n_features"], hidden)  # type: ignore[arg-type]
    tensors = {f"actor.{k}": v.detach().clone().contiguous() for k, v in actor.state_dict().items()}
    if meta_edit is not None:
        meta_edit(meta)
    if tensor_edit is not None:
        tensor_edit(tensors)
    return raw_safetensors(tensors, meta)
