"""Options shared by ``engage`` and ``serve``: the signing key, the mock's faults and the
safety layer's settings.

Faults are injected by the embedded mock SITL (``sitl_mock.mavlink.faults``); against
real vehicles (``--connect``) there is nothing to inject them into, so they are refused.
The signing key works both ways: the bridge signs and verifies, and the embedded mock
gets the same key.

One builder per kind serves every surface (``engage`` flags, ``serve``'s ``[faults]`` and
``[safety]`` sections, the REST start request): each passes ``names``, how the user wrote
each field (``--loss``, ``faults.loss_pct``), so every refusal names what was typed, and
an optional ``base`` the given values overlay (the REST request over ``serve``'s config).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

from swarmctl.errors import SwarmctlError

__all__ = [
    "ENGAGE_FAULT_FLAGS",
    "ENGAGE_SAFETY_FLAGS",
    "FaultOptionError",
    "build_faults",
    "build_safety",
    "engage_faults",
    "read_signing_key",
    "signing_config",
]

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

Names = Mapping[str, str] | Callable[[str], str]


class FaultOptionError(SwarmctlError):
    """A fault, signing or safety option is unusable; ``option`` names it as the user
    wrote it, ``problem`` says why."""

    def __init__(self, option: str, problem: str) -> None:
        self.option = option
        self.problem = problem
        super().__init__(f"{option}: {problem}")


def _namer(names: Names) -> Callable[[str], str]:
    if callable(names):
        return names
    return lambda key: names.get(key, key)


def read_signing_key(path: Path | str | None) -> bytes | None:
    """The 32-byte secret of a key file, or None without one."""
    if path is None:
        return None
    from swarmcore.signing import SigningKeyError, load_key

    try:
        return load_key(path)
    except SigningKeyError as exc:
        raise FaultOptionError("--signing-key", exc.problem) from None


def signing_config(key: bytes | None) -> Any:
    """The bridge's :class:`~swarmcore.signing.SigningConfig` (None: signing off)."""
    if key is None:
        return None
    from swarmcore.signing import SigningConfig

    return SigningConfig(key)


def build_faults(
    values: Mapping[str, Any],
    *,
    embedded: bool,
    scenario: Any = None,
    names: Names = ENGAGE_FAULT_FLAGS,
    base: Any = None,
    where: str = "--connect",
) -> Any:
    """A validated :class:`~sitl_mock.mavlink.faults.FaultConfig`, or None when it
    injects nothing.

    ``values``: FaultConfig fields (windows may be text, ``"2@10-25"``) over ``base``
    (a FaultConfig; None: no fault). ``scenario``: every system id a fault names must be
    one of its embedded mock's vehicles, and refused modes a pursuer's. ``embedded``
    False (real vehicles, ``where`` names how they were chosen): any fault is refused.
    """
    import pydantic

    from swarmcore.faults import FaultConfig

    name = _namer(names)
    merged = {**(base.model_dump() if base is not None else {}), **dict(values)}
    try:
        faults = FaultConfig.model_validate(merged)
    except pydantic.ValidationError as exc:
        problems = []
        for e in exc.errors():
            loc = e.get("loc") or ("?",)
            msg = str(e.get("msg", "")).removeprefix("Value error, ")
            problems.append(f"{name(str(loc[0]))}: {msg}")
        raise FaultOptionError("fault options", "; ".join(problems)) from None
    if not faults.active:
        return None
    if not embedded:
        none = FaultConfig()
        given = [k for k in FaultConfig.model_fields if getattr(faults, k) != getattr(none, k)]
        raise FaultOptionError(
            "/".join(name(k) for k in given if k != "seed"),
            f"faults are injected by the embedded mock SITL; they cannot be used with {where}",
        )
    if scenario is not None:
        from swarmctl.registry import default_roster

        p_ids, t_ids = default_roster(scenario)
        def span(ids: list[int]) -> str:
            return f"{ids[0]}..{ids[-1]}" if len(ids) > 1 else str(ids[0])

        pursuers = f"pursuers {span(p_ids)}"
        every = f"{pursuers}, targets {span(t_ids)}"
        for key, ids, allowed, what in (
            ("kill", {w.system_id for w in faults.kill}, {*p_ids, *t_ids}, every),
            ("gps_glitch", {g.system_id for g in faults.gps_glitch}, {*p_ids, *t_ids}, every),
            ("refuse_modes", set(faults.refuse_modes), set(p_ids), pursuers),
        ):
            unknown = sorted(ids - allowed)
            if unknown:
                raise FaultOptionError(
                    name(key),
                    f"no such vehicle in {scenario.name}'s embedded mock: system id(s) "
                    f"{unknown} (it flies {what})",
                )
    return faults


def engage_faults(
    values: Mapping[str, Any], *, embedded: bool, scenario: Any = None
) -> Any:
    """``engage``'s fault flags (FaultConfig fields, defaults included) as a FaultConfig."""
    return build_faults(values, embedded=embedded, scenario=scenario, names=ENGAGE_FAULT_FLAGS)


def build_safety(
    values: Mapping[str, Any],
    scenario: Any,
    *,
    names: Names = ENGAGE_SAFETY_FLAGS,
    base: Any = None,
) -> Any:
    """A :class:`~swarmctl.safety.SafetyConfig` of ``values`` (its fields; None: keep)
    over ``base`` (None: the defaults), checked against ``scenario``'s arena: a
    refusal names the setting as the user wrote it and the bound it broke."""
    import dataclasses

    from swarmctl.safety import SafetyConfig, SafetySettingError

    name = _namer(names)
    unknown = sorted(set(values) - {f.name for f in dataclasses.fields(SafetyConfig)})
    if unknown:
        raise FaultOptionError(name(unknown[0]), "not a safety setting")
    given = {k: v for k, v in values.items() if v is not None}
    try:
        cfg = dataclasses.replace(base or SafetyConfig(), **given)
        return cfg.check(scenario)
    except SafetySettingError as exc:
        raise FaultOptionError(name(exc.key), exc.problem) from None
