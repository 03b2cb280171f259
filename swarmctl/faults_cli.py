"""How ``engage`` (and ``sitl``) name the fault and safety fields on the command line.

The fields themselves are the engagement spec's (:class:`~swarmcore.faults.FaultConfig`,
:class:`~swarmctl.safety.SafetyConfig`, validated in :mod:`swarmctl.spec`); these maps
only let a refusal name the flag the user typed (``--loss``) instead of the field
(``faults.loss_pct``).
"""

from __future__ import annotations

__all__ = ["ENGAGE_FAULT_FLAGS", "ENGAGE_SAFETY_FLAGS"]

#: FaultConfig field -> the ``engage`` (and ``sitl``) flag that sets it
ENGAGE_FAULT_FLAGS = {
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
ENGAGE_SAFETY_FLAGS = {
    "enabled": "--no-safety",
    "fence_margin_m": "--fence-margin-m",
    "vertical_margin_m": "--vertical-margin-m",
    "min_separation_m": "--separation-m",
}
