"""Options shared by ``engage`` and ``serve``: the signing key and the mock's faults.

Faults are injected by the embedded mock SITL (``sitl_mock.mavlink.faults``); against
real vehicles (``--connect``) there is nothing to inject them into, so they are refused.
The signing key works both ways: the bridge signs and verifies, and the embedded mock
gets the same key.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from swarmctl.errors import SwarmctlError

__all__ = ["FaultOptionError", "engage_faults", "read_signing_key", "signing_config"]

_FLAGS = {
    "loss_pct": "--loss",
    "latency_ms": "--latency-ms",
    "jitter_ms": "--jitter-ms",
    "kill": "--kill-vehicle",
}


class FaultOptionError(SwarmctlError):
    """A fault or signing option is unusable; ``option`` names it, ``problem`` says why."""

    def __init__(self, option: str, problem: str) -> None:
        self.option = option
        self.problem = problem
        super().__init__(f"{option}: {problem}")


def read_signing_key(path: Path | str | None) -> bytes | None:
    """The 32-byte secret of a key file, or None without one."""
    if path is None:
        return None
    from sitl_mock.signing import SigningKeyError, load_key

    try:
        return load_key(path)
    except SigningKeyError as exc:
        raise FaultOptionError("--signing-key", exc.problem) from None


def signing_config(key: bytes | None) -> Any:
    """The bridge's :class:`~sitl_mock.signing.SigningConfig` (None: signing off)."""
    if key is None:
        return None
    from sitl_mock.signing import SigningConfig

    return SigningConfig(key)


def engage_faults(
    loss_pct: float,
    latency_ms: float,
    jitter_ms: float,
    kill: list[str] | None,
    *,
    embedded: bool,
) -> Any:
    """A :class:`~sitl_mock.mavlink.faults.FaultConfig` (None when no fault is asked for)."""
    import pydantic

    from sitl_mock.mavlink.faults import FaultConfig

    asked = loss_pct != 0.0 or latency_ms != 0.0 or jitter_ms != 0.0 or bool(kill)
    if not asked:
        return None
    if not embedded:
        raise FaultOptionError(
            "--loss/--latency-ms/--jitter-ms/--kill-vehicle",
            "faults are injected by the embedded mock SITL; they cannot be used with --connect",
        )
    try:
        return FaultConfig(
            loss_pct=loss_pct,
            latency_ms=latency_ms,
            jitter_ms=jitter_ms,
            kill=list(kill or []),  # type: ignore[arg-type]  # text, parsed by the model
        )
    except pydantic.ValidationError as exc:
        problems = []
        for e in exc.errors():
            loc = e.get("loc") or ("?",)
            problems.append(f"{_FLAGS.get(str(loc[0]), str(loc[0]))}: {e.get('msg')}")
        raise FaultOptionError("fault options", "; ".join(problems)) from None
