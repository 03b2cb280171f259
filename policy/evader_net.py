"""The learned evader's network and checkpoints (issue 12: an evader that fights back).

The network is a small MLP, one set of weights shared by every evader: ``(B, Ne, F)``
observations (:func:`swarmcore.evader.evader_observation`, layout ``evader-obs-v1``) ->
``(B, Ne, 4)`` outputs in ``[-1, 1]`` (tanh), which the world turns into actions under
the scenario's evader limits (:func:`swarmcore.evader.learned_actions`: a velocity
command of at most ``evader.v_max_m_s`` and a loop gain). The world evaluates it on the
whole batch once per step (``BatchedWorld(evader_policy=...)``).

A checkpoint is one safetensors file like the pursuers' (``policy.checkpoint``: never
pickle; the header is validated before any tensor is used): tensors ``net.*``, metadata
``algo`` ``evader-mlp`` with the observation layout, the architecture and the training.
The shipped ones are ``policy/checkpoints/evader-<scenario>.safetensors``
(:func:`shipped_evader`); :func:`resolve_evader` picks a path or the shipped one.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import save as st_save
from torch import nn

from policy.checkpoint import Checkpoint, git_commit, read_checkpoint, write_checkpoint
from policy.errors import CheckpointError, CheckpointIncompatible
from policy.networks import mlp
from swarmcore.evader import EVADER_ACTION_SIZE, EVADER_OBS_FEATURES, EVADER_OBS_LAYOUT
from swarmcore.scenario import Scenario

__all__ = [
    "EVADER_ALGO",
    "EvaderMLP",
    "EvaderSpecError",
    "LearnedEvader",
    "evader_meta",
    "load_evader",
    "resolve_evader",
    "save_evader",
    "shipped_evader",
]

#: The ``algo`` of an evader checkpoint (a pursuer checkpoint is refused by it).
EVADER_ALGO = "evader-mlp"
DEFAULT_HIDDEN = 32


class EvaderSpecError(ValueError):
    """No learned evader can be found for this scenario (none shipped, a bad file)."""


class EvaderMLP(nn.Module):
    """``(..., EVADER_OBS_FEATURES)`` -> ``(..., EVADER_ACTION_SIZE)`` in ``[-1, 1]``."""

    def __init__(self, hidden: int = DEFAULT_HIDDEN) -> None:
        super().__init__()
        self.hidden = hidden
        self.net = mlp([EVADER_OBS_FEATURES, hidden, hidden, EVADER_ACTION_SIZE])

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self.net(obs))


def evader_meta(scenario: Scenario, hidden: int, training: dict[str, Any]) -> dict[str, Any]:
    """The metadata of an evader checkpoint trained on ``scenario``."""
    return {
        "algo": EVADER_ALGO,
        "architecture": {"kind": "mlp", "hidden": hidden, "n_features": EVADER_OBS_FEATURES},
        "observation": {"layout": EVADER_OBS_LAYOUT, "n_features": EVADER_OBS_FEATURES},
        "action": {"kind": "velocity-gain", "size": EVADER_ACTION_SIZE},
        "teams": {"pursuers": scenario.n_pursuers, "evaders": scenario.n_evaders},
        "scenario": scenario.label,
        "training": training,
        "git_commit": git_commit(),
        "evaluation": training.get("evaluation", {}),
    }


def save_evader(path: str | Path, net: EvaderMLP, meta: dict[str, Any]) -> Path:
    """Write ``net`` and ``meta`` as one safetensors checkpoint (atomically)."""
    tensors = {f"net.{k}": v.detach().clone() for k, v in net.net.state_dict().items()}
    return write_checkpoint(path, tensors, meta)


class LearnedEvader:
    """A checkpoint's evader network, callable as ``BatchedWorld``'s ``evader_policy``."""

    def __init__(self, ckpt: Checkpoint, *, name: str | None = None) -> None:
        meta = ckpt.meta
        self.meta = meta
        self.source = ckpt.source
        self.name = name or f"learned:{Path(ckpt.source).name}"
        #: the checkpoint file's sha256 (None: built in memory), what results record
        self.sha256: str | None = ckpt.sha256 or None
        if meta.get("algo") != EVADER_ALGO:
            raise CheckpointIncompatible(
                ckpt.source,
                f"algo {meta.get('algo')!r} is not a learned evader ({EVADER_ALGO!r}); "
                "a pursuer checkpoint goes to --policy",
            )
        obs = meta.get("observation")
        if not isinstance(obs, dict) or obs.get("layout") != EVADER_OBS_LAYOUT:
            got = obs.get("layout") if isinstance(obs, dict) else obs
            raise CheckpointIncompatible(
                ckpt.source, f"observation layout {got!r}; this code builds {EVADER_OBS_LAYOUT!r}"
            )
        try:
            hidden = int(meta["architecture"]["hidden"])
            if not 1 <= hidden <= 4096:
                raise ValueError(f"hidden size {hidden}")
        except (KeyError, TypeError, ValueError) as exc:
            raise CheckpointIncompatible(
                ckpt.source, f"metadata does not describe an evader network ({exc})"
            ) from exc
        self.net = EvaderMLP(hidden)
        try:
            self.net.net.load_state_dict(ckpt.group("net"), strict=True)
        except RuntimeError as exc:
            first = str(exc).splitlines()[0] if str(exc) else "shape mismatch"
            raise CheckpointIncompatible(
                ckpt.source, f"weights do not fit the evader network: {first}"
            ) from exc
        self.net.eval().requires_grad_(False)

    def __call__(self, obs: torch.Tensor) -> torch.Tensor:
        with torch.inference_mode():
            return self.net(obs.to(torch.float32)).to(obs.dtype)

    def to_bytes(self) -> bytes:
        """The checkpoint as bytes (weights and metadata), e.g. for an executor's workers."""
        state = self.net.net.state_dict()
        tensors = {f"net.{k}": v.detach().contiguous() for k, v in state.items()}
        return st_save(tensors, metadata={"swarmctl": json.dumps(self.meta, sort_keys=True)})


def load_evader(src: str | Path | bytes, *, name: str | None = None) -> LearnedEvader:
    """Read, validate and wrap an evader checkpoint (raises :class:`CheckpointError`)."""
    return LearnedEvader(read_checkpoint(src), name=name)


def shipped_evader(scenario_name: str) -> Path | None:
    """``policy/checkpoints/evader-<scenario>.safetensors`` if it is shipped."""
    path = Path(__file__).resolve().parent / "checkpoints" / f"evader-{scenario_name}.safetensors"
    return path if path.is_file() else None


def resolve_evader(path: str | Path | None, scenario: Scenario) -> LearnedEvader:
    """The learned evader of ``path``, or (None) the one shipped for ``scenario``."""
    if path is None:
        shipped = shipped_evader(scenario.name)
        if shipped is None:
            raise EvaderSpecError(
                f"no learned evader is shipped for scenario {scenario.name!r}: give a "
                "checkpoint (eval --evader-checkpoint PATH; scripts/train_evader.py makes one)"
            )
        path, name = shipped, "learned"
    else:
        name = f"learned:{Path(path).name}"
    try:
        return load_evader(path, name=name)
    except CheckpointError as exc:
        raise EvaderSpecError(str(exc)) from exc
