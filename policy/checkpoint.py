"""Checkpoints: one safetensors file, weights plus JSON metadata in its header.

A checkpoint is data, never code: it is read with ``safetensors`` (no pickle), and a
hot-swapped one arrives over the network, so reading validates everything before any
tensor is used: the header (size, JSON, the ``swarmctl`` metadata entry and its format
version), every tensor's dtype and finiteness. Each problem raises its own
:class:`~policy.errors.CheckpointError` subclass naming the file and the problem.

Layout: tensor names are ``<module>.<parameter>`` (``actor.net.gru.weight_ih_l0``);
the metadata's ``swarmctl`` entry is a JSON object with at least ``format``, ``algo``,
``architecture``, ``observation``, ``action``, ``teams``, ``scenario``, ``training``,
``git_commit`` and ``evaluation``. Training checkpoints (``resume.safetensors``) also
hold the critic, the target networks and the optimiser state; shipped ones the actor.
"""

from __future__ import annotations

import hashlib
import json
import os
import struct
import subprocess
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError
from safetensors.torch import load as st_load
from safetensors.torch import save as st_save

from policy.errors import (
    CheckpointCorrupt,
    CheckpointError,
    CheckpointIncompatible,
    CheckpointNonFinite,
)

__all__ = [
    "CHECKPOINT_FORMAT",
    "MAX_CHECKPOINT_BYTES",
    "Checkpoint",
    "git_commit",
    "read_checkpoint",
    "write_checkpoint",
]

CHECKPOINT_FORMAT = 1
MAX_CHECKPOINT_BYTES = 64 * 1024 * 1024
_REQUIRED_KEYS = ("format", "algo", "architecture", "observation", "action", "teams", "scenario")


@dataclass(frozen=True)
class Checkpoint:
    meta: dict[str, Any]
    tensors: dict[str, torch.Tensor]
    source: str
    #: sha256 of the file's bytes (the id the control plane gives a policy; results record
    #: it as the checkpoint they were flown with); empty for one built in memory
    sha256: str = ""

    def group(self, prefix: str) -> dict[str, torch.Tensor]:
        """The tensors under ``prefix.`` with the prefix removed (a module's state dict)."""
        p = prefix + "."
        return {k[len(p) :]: v for k, v in self.tensors.items() if k.startswith(p)}


def git_commit() -> str:
    """The source tree's commit, or ``unknown`` outside a git checkout."""
    try:
        out = subprocess.run(
            ["git", "rev-parse", "HEAD"],
            capture_output=True,
            text=True,
            timeout=5,
            cwd=Path(__file__).resolve().parent,
            check=False,
        )
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return out.stdout.strip() if out.returncode == 0 else "unknown"


def write_checkpoint(
    path: str | Path, tensors: dict[str, torch.Tensor], meta: dict[str, Any]
) -> Path:
    """Write atomically (temp file + rename) so a reader never sees half a checkpoint."""
    path = Path(path)
    meta = {"format": CHECKPOINT_FORMAT, **meta}
    flat = {k: v.detach().contiguous().cpu() for k, v in tensors.items()}
    data = st_save(flat, metadata={"swarmctl": json.dumps(meta, sort_keys=True)})
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_bytes(data)
    os.replace(tmp, path)
    return path


def _header(data: bytes, source: str) -> dict[str, Any]:
    if len(data) < 8:
        raise CheckpointCorrupt(source, f"file is {len(data)} bytes: too short to be safetensors")
    (n,) = struct.unpack("<Q", data[:8])
    if n > len(data) - 8:
        raise CheckpointCorrupt(
            source, f"truncated: header claims {n} bytes but only {len(data) - 8} follow"
        )
    try:
        header = json.loads(data[8 : 8 + n].decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise CheckpointCorrupt(source, f"header is not valid JSON ({exc})") from exc
    if not isinstance(header, dict):
        raise CheckpointCorrupt(source, "header is not a JSON object")
    return header


def read_checkpoint(src: str | Path | bytes, *, source: str | None = None) -> Checkpoint:
    """Read and validate a checkpoint from a path or from raw bytes."""
    if isinstance(src, bytes):
        data, name = src, source or "<bytes>"
    else:
        name = source or str(src)
        try:
            size = Path(src).stat().st_size
            if size > MAX_CHECKPOINT_BYTES:
                raise CheckpointError(
                    name, f"file is {size} bytes, above the {MAX_CHECKPOINT_BYTES} limit"
                )
            data = Path(src).read_bytes()
        except OSError as exc:
            raise CheckpointError(name, f"cannot read the file: {exc.strerror}") from exc
    if len(data) > MAX_CHECKPOINT_BYTES:
        raise CheckpointError(name, f"{len(data)} bytes, above the {MAX_CHECKPOINT_BYTES} limit")
    header = _header(data, name)
    raw_meta = (header.get("__metadata__") or {}).get("swarmctl")
    if raw_meta is None:
        raise CheckpointCorrupt(
            name, "no swarmctl metadata in the header: not a swarmctl checkpoint"
        )
    try:
        meta = json.loads(raw_meta)
    except json.JSONDecodeError as exc:
        raise CheckpointCorrupt(name, f"swarmctl metadata is not valid JSON ({exc})") from exc
    if not isinstance(meta, dict):
        raise CheckpointCorrupt(name, "swarmctl metadata is not a JSON object")
    missing = [k for k in _REQUIRED_KEYS if k not in meta]
    if missing:
        raise CheckpointCorrupt(name, f"metadata lacks {', '.join(missing)}")
    if meta["format"] != CHECKPOINT_FORMAT:
        raise CheckpointIncompatible(
            name, f"format {meta['format']!r}, this code reads format {CHECKPOINT_FORMAT}"
        )
    try:
        tensors = st_load(data)
    except (SafetensorError, ValueError, RuntimeError) as exc:
        raise CheckpointCorrupt(name, f"tensor data unreadable ({exc})") from exc
    for key, t in tensors.items():
        if not t.is_floating_point():
            if key.endswith(".step"):
                continue
            raise CheckpointIncompatible(
                name, f"tensor {key!r} has dtype {t.dtype}, expected float"
            )
        if not bool(torch.isfinite(t).all()):
            raise CheckpointNonFinite(name, key)
    return Checkpoint(
        meta=meta, tensors=tensors, source=name, sha256=hashlib.sha256(data).hexdigest()
    )
