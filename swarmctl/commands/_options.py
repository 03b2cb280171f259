"""Options that several commands take, each declared once.

The fault flags (``engage`` and ``sitl``), the signing key and the safety layer's flags
are typed ``Annotated`` aliases here; a command lists them as parameters (Typer needs
each one in the signature) with its default. The fields they set are the engagement
spec's (:class:`~swarmcore.faults.FaultConfig`, :class:`~swarmctl.safety.SafetyConfig`),
and :data:`FAULT_FLAGS` / :data:`SAFETY_FLAGS` let a refusal name the flag the user
typed (``--loss``) instead of the field (``faults.loss_pct``).
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

import typer

__all__ = [
    "FAULT_FLAGS",
    "SAFETY_FLAGS",
    "FaultSeed",
    "GpsGlitch",
    "JitterMs",
    "KillVehicle",
    "LatencyMs",
    "Loss",
    "RefuseModes",
    "Reorder",
    "SigningKey",
    "TelemetryRateFactor",
    "TelemetryRateFromS",
    "fault_values",
]

#: FaultConfig field -> the flag that sets it
FAULT_FLAGS = {
    "loss_pct": "--loss",
    "latency_ms": "--latency-ms",
    "jitter_ms": "--jitter-ms",
    "reorder": "--reorder",
    "telemetry_rate_factor": "--telemetry-rate-factor",
    "telemetry_rate_from_s": "--telemetry-rate-from-s",
    "kill": "--kill-vehicle",
    "refuse_modes": "--refuse-modes",
    "gps_glitch": "--gps-glitch",
    "seed": "--fault-seed",
}
#: SafetyConfig field -> the ``engage`` flag that sets it
SAFETY_FLAGS = {
    "enabled": "--no-safety",
    "fence_margin_m": "--fence-margin-m",
    "vertical_margin_m": "--vertical-margin-m",
    "min_separation_m": "--separation-m",
}

Loss = Annotated[
    float, typer.Option("--loss", help="Mock fault: datagram loss in percent, each direction.")
]
LatencyMs = Annotated[
    float, typer.Option("--latency-ms", help="Mock fault: one-way delay, simulated ms.")
]
JitterMs = Annotated[
    float, typer.Option("--jitter-ms", help="Mock fault: uniform ± jitter on the delay, ms.")
]
Reorder = Annotated[
    bool, typer.Option("--reorder", help="Mock fault: let the jitter reorder datagrams.")
]
TelemetryRateFactor = Annotated[
    float,
    typer.Option(
        "--telemetry-rate-factor",
        help="Mock fault: streams (not HEARTBEAT) at this fraction of their rate.",
    ),
]
TelemetryRateFromS = Annotated[
    float,
    typer.Option(
        "--telemetry-rate-from-s", help="Mock fault: when the rate drop starts (simulated s)."
    ),
]
KillVehicle = Annotated[
    list[str] | None,
    typer.Option(
        "--kill-vehicle",
        help="Mock fault: SYSID@S[-S]: the vehicle's link dead from S (until S); repeatable.",
    ),
]
RefuseModes = Annotated[
    list[int] | None,
    typer.Option(
        "--refuse-modes", help="Mock fault: this pursuer refuses every mode change; repeatable."
    ),
]
GpsGlitch = Annotated[
    list[str] | None,
    typer.Option(
        "--gps-glitch",
        help="Mock fault: SYSID@S[-S]:METERS: the vehicle reports a position shifted by "
        "METERS horizontally; repeatable.",
    ),
]
FaultSeed = Annotated[
    int | None,
    typer.Option("--fault-seed", help="Seed of the mock's faults (default: from --seed)."),
]
SigningKey = Annotated[
    Path | None,
    typer.Option(
        "--signing-key",
        help="MAVLink 2 signing key file (32 raw bytes or 64 hex): sign everything sent, "
        "drop unsigned, MAVLink 1, wrongly signed and replayed input (the mock too).",
    ),
]


def fault_values(
    *,
    loss: float,
    latency_ms: float,
    jitter_ms: float,
    reorder: bool,
    telemetry_rate_factor: float,
    telemetry_rate_from_s: float,
    kill_vehicle: list[str] | None,
    refuse_modes: list[int] | None,
    gps_glitch: list[str] | None,
    fault_seed: int | None,
) -> dict[str, Any]:
    """The fault flags as :class:`~swarmcore.faults.FaultConfig` fields (validated by
    the spec; ``seed`` left out when not given)."""
    out: dict[str, Any] = {
        "loss_pct": loss,
        "latency_ms": latency_ms,
        "jitter_ms": jitter_ms,
        "reorder": reorder,
        "telemetry_rate_factor": telemetry_rate_factor,
        "telemetry_rate_from_s": telemetry_rate_from_s,
        "kill": kill_vehicle or [],
        "refuse_modes": refuse_modes or [],
        "gps_glitch": gps_glitch or [],
    }
    if fault_seed is not None:
        out["seed"] = fault_seed
    return out
