"""Exceptions of the policy package: one small hierarchy, data as attributes."""

from __future__ import annotations

from pathlib import Path

__all__ = [
    "CheckpointCorrupt",
    "CheckpointError",
    "CheckpointIncompatible",
    "CheckpointNonFinite",
    "PolicyError",
    "TrainingError",
]


class PolicyError(Exception):
    """Base class of every error raised by ``policy``."""


class TrainingError(PolicyError):
    """A training run cannot start or go on (bad config, unusable resume directory)."""


class CheckpointError(PolicyError):
    """A checkpoint cannot be used; ``source`` names the file, ``problem`` says why."""

    def __init__(self, source: str | Path, problem: str) -> None:
        self.source = str(source)
        self.problem = problem
        super().__init__(f"checkpoint {self.source}: {problem}")


class CheckpointCorrupt(CheckpointError):
    """Not a readable safetensors file: truncated, garbled header, missing tensors."""


class CheckpointNonFinite(CheckpointError):
    """A weight tensor holds NaN or infinity; ``tensor`` names it."""

    def __init__(self, source: str | Path, tensor: str) -> None:
        self.tensor = tensor
        super().__init__(source, f"tensor {tensor!r} holds NaN or infinite values")


class CheckpointIncompatible(CheckpointError):
    """A well-formed checkpoint that cannot fly this scenario or this code version."""
