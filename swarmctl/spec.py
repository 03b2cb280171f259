"""One engagement, whole: :class:`EngagementSpec`, built by every front end.

``swarmctl engage``'s flags, ``swarmctl serve``'s ``swarmctl.toml`` and a REST start
request (``POST /engagements``) all build the same pydantic model, with one validation and
one set of error messages; :func:`swarmctl.flight.fly` flies it. A front end only says how
its user wrote each field (``--loss``, ``faults.loss_pct``), so a refusal names what was
typed:

- **field checks** (types, ranges, unknown keys) are pydantic's, on the model;
- **cross-field checks** that need no scenario (faults or ``--grounded`` with real links)
  are the model's validators;
- **checks against the scenario** (team sizes, a fence that fits the arena, faults naming
  vehicles that exist) are :meth:`EngagementSpec.resolve`, which returns the
  :class:`Engagement` to fly: the scenario loaded, the roster, the key read, the settings
  checked.

Every problem is a :class:`SpecError` carrying ``(field path, problem)`` pairs; the front
end renders them with its own names (:meth:`SpecError.render`).

The layout follows ``swarmctl.toml``: the engagement's own keys at the top, then
``vehicles`` (links or the embedded mock, who is who, take-off, signing), ``safety``
(:class:`~swarmctl.safety.SafetyConfig`) and ``faults``
(:class:`~swarmcore.faults.FaultConfig`, the embedded mock's).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, Literal

from pydantic import (
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Field,
    ValidationError,
    field_validator,
    model_validator,
)

from swarmcore.faults import FaultConfig
from swarmctl.errors import SwarmctlError
from swarmctl.safety import SafetyConfig, SafetySettingError

if TYPE_CHECKING:
    from swarmcore.scenario import Scenario

__all__ = [
    "Engagement",
    "EngagementSpec",
    "SpecError",
    "Speedup",
    "VehiclesSpec",
    "deep_merge",
    "describe_validation",
    "problems_of",
]

SysId = Annotated[int, Field(ge=1, le=254)]


def _speedup(v: Any) -> float | str:
    if isinstance(v, str) and v.strip().lower() == "max":
        return "max"
    if isinstance(v, bool) or not isinstance(v, int | float | str):
        raise ValueError(f"must be a number in (0, 1000] or \"max\", got {v!r}")
    try:
        x = float(v)
    except ValueError:
        raise ValueError(f"must be a number in (0, 1000] or \"max\", got {v!r}") from None
    if not (math.isfinite(x) and 0 < x <= 1000):
        raise ValueError(f"must be a number in (0, 1000] or \"max\", got {v!r}")
    return x


#: ``speedup``: simulated seconds per wall second in (0, 1000], or ``"max"`` (lockstep)
Speedup = Annotated[float | Literal["max"], BeforeValidator(_speedup)]
Icao = Annotated[int, Field(ge=0, le=0xFFFFFF)]
#: How a front end names a field: a mapping of dotted paths, or a function of one.
Names = Mapping[str, str] | Callable[[str], str]


class SpecError(SwarmctlError, ValueError):
    """An engagement that cannot fly as specified.

    ``problems``: ``(field, problem)`` pairs, ``field`` a dotted path of the spec
    (``safety.fence_margin_m``, ``vehicles.targets``) or ``""`` for the whole spec.
    ``str()`` names the fields by their paths; :meth:`render` by a front end's names.
    """

    def __init__(self, problems: Iterable[tuple[str, str]]) -> None:
        self.problems = list(problems)
        super().__init__(self.render())

    def render(self, names: Names | None = None) -> str:
        name = _namer(names)
        return "; ".join(f"{name(f)}: {p}" if f else p for f, p in self.problems)

    @property
    def fields(self) -> list[str]:
        return [f for f, _ in self.problems]


def _namer(names: Names | None) -> Callable[[str], str]:
    if names is None:
        return lambda k: k
    if callable(names):
        return names
    return lambda k: names.get(k, k)


def describe_validation(exc: ValidationError, prefix: str = "") -> list[tuple[str, str]]:
    """pydantic's errors as ``(dotted path, problem)`` pairs, worded for people."""
    out = []
    for err in exc.errors():
        path = prefix + ".".join(str(p) for p in err["loc"] if not isinstance(p, int))
        msg = str(err["msg"]).removeprefix("Value error, ")
        if err["type"] == "extra_forbidden":
            msg = "unknown key (check its spelling)"
        out.append((path, msg))
    return out


def deep_merge(base: Mapping[str, Any], over: Mapping[str, Any]) -> dict[str, Any]:
    """``over``'s keys over ``base``'s, nested mappings merged key by key."""
    out = dict(base)
    for k, v in over.items():
        if isinstance(v, Mapping) and isinstance(out.get(k), Mapping):
            out[k] = deep_merge(out[k], v)
        else:
            out[k] = v
    return out


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid")


class VehiclesSpec(_Model):
    """Where the vehicles are and who is who: real links, or the embedded mock SITL."""

    connect: list[str] = Field(
        default_factory=list,
        description="MAVLink URLs (udpin:/udpout:/tcp:HOST:PORT), one link each; "
        "empty: fly the embedded mock SITL on loopback",
    )
    live: bool = Field(default=False, description="allow arming and mode changes of real vehicles")
    pursuers: list[SysId] | None = Field(
        default=None, description="pursuer system ids (default 1..N, as the mock numbers them)"
    )
    targets: list[SysId] | None = Field(
        default=None, description="target system ids (default 101..)"
    )
    adsb: bool = Field(
        default=False, description="track the targets from ADSB_VEHICLE instead of their links"
    )
    adsb_icao: list[Icao] | None = Field(
        default=None,
        description="the targets' ICAO addresses in target order (default: the embedded "
        "mock's); implies adsb",
    )
    takeoff: bool = Field(
        default=False,
        description="arm, take off and fly grounded pursuers to their deployment first",
    )
    grounded: bool = Field(
        default=False,
        description="embedded mock only: its pursuers start disarmed on the ground",
    )
    deploy_tolerance_m: float = Field(
        default=5.0, gt=0, allow_inf_nan=False,
        description="take-off: metres from its deployment point that count as there",
    )
    autopilot: Literal["px4", "ardupilot"] = Field(
        default="px4", description="embedded mock only: the autopilot it behaves as"
    )
    dynamics: Literal["pointmass", "multirotor"] = Field(
        default="pointmass",
        description="embedded mock only: its pursuers fly the point mass or a multirotor "
        "(attitude and rate loops, yaw slew, motor lag, drag, gusts: swarmcore.multirotor)",
    )
    v_top_m_s: float | None = Field(
        default=None, gt=0, lt=200, allow_inf_nan=False,
        description="dynamics multirotor: top speed at the tilt limit, set by drag (default: "
        "the scenario's v_max_m_s; stock SITL copters reach 12-15 m/s)",
    )
    drag_ff: bool | None = Field(
        default=None,
        description="add the drag each pursuer meets (fitted online from its telemetry) to "
        "the learned policy's thrust, so an airframe with drag flies what the point-mass "
        "policy means (policy.drag_comp; the rule-based pursuer cancels drag itself); "
        "default: on where the pursuers have drag (real vehicles and the multirotor mock), "
        "off on the point-mass mock",
    )
    signing_key_file: Path | None = Field(
        default=None,
        description="MAVLink 2 signing key file (32 raw bytes or 64 hex); the embedded mock "
        "gets the same key",
    )
    forward: list[str] = Field(
        default_factory=list,
        description="other ground stations (udp:HOST:PORT) that get every vehicle's MAVLink "
        "and may send to the vehicles, as mavlink-router does; a mode change from one "
        "releases that vehicle",
    )

    @field_validator("connect")
    @classmethod
    def _urls(cls, urls: list[str]) -> list[str]:
        from swarmctl.errors import LinkError
        from swarmctl.link import parse_link_url

        for url in urls:
            try:
                parse_link_url(url)
            except LinkError as exc:
                raise ValueError(f"{url!r}: {exc.reason}") from None
        return urls

    @field_validator("forward")
    @classmethod
    def _forward(cls, urls: list[str]) -> list[str]:
        from swarmctl.forward import parse_forward_urls

        parse_forward_urls(urls)  # a ValueError naming the bad one
        return urls

    @field_validator("pursuers", "targets", "adsb_icao")
    @classmethod
    def _no_repeats(cls, ids: list[int] | None) -> list[int] | None:
        if ids is not None:
            if not ids:
                raise ValueError("an empty list: leave the key out for the default")
            seen = {i for i in ids if ids.count(i) > 1}
            if seen:
                raise ValueError(f"listed twice: {sorted(seen)}")
        return ids

    @model_validator(mode="after")
    def _consistent(self) -> VehiclesSpec:
        if self.adsb_icao is not None:
            self.adsb = True
        problems: list[tuple[str, str]] = []
        if self.v_top_m_s is not None and self.dynamics != "multirotor":
            problems.append((
                "v_top_m_s", "is the multirotor's top speed: it needs dynamics multirotor"
            ))
        if self.connect:
            if self.dynamics != "pointmass":
                problems.append((
                    "dynamics",
                    "chooses the embedded mock's vehicle model; real vehicles fly as they are",
                ))
            if self.grounded:
                problems.append((
                    "grounded",
                    "starts the embedded mock's pursuers on the ground; real vehicles are "
                    "where they are",
                ))
            if self.adsb and self.adsb_icao is None:
                problems.append((
                    "adsb",
                    "with real links the targets' ICAO addresses must be given: only the "
                    "embedded mock's are known",
                ))
        elif self.pursuers is not None or self.targets is not None:
            problems.append((
                "pursuers" if self.pursuers is not None else "targets",
                "renumbers real vehicles; the embedded mock numbers its own (pursuers "
                "1..N, targets 101..)",
            ))
        if problems:
            raise SpecError(problems)
        return self

    @property
    def embedded(self) -> bool:
        return not self.connect

    @property
    def drag_ff_on(self) -> bool:
        """Whether the controller compensates drag: as set, else where the pursuers have
        drag (any real vehicle, the multirotor mock) and not on the point mass, which has
        none (there it would only fit noise)."""
        if self.drag_ff is not None:
            return self.drag_ff
        return not self.embedded or self.dynamics == "multirotor"


class EngagementSpec(_Model):
    """One engagement: what flies, against what, where and how; see the module doc."""

    scenario: str = Field(default="5v2", description="built-in scenario name or TOML path")
    policy: str | None = Field(
        default=None,
        description="heuristic, intercept, course, brnn, maddpg or a .safetensors path (default: "
        "brnn where a checkpoint ships for the scenario, else heuristic)",
    )
    seed: int = Field(default=0, ge=0, description="deployment seed (and the mock's)")
    speedup: Speedup = Field(
        default=1.0,
        description="simulated seconds per wall second, or \"max\": mock and bridge in "
        "lockstep on a virtual clock, as fast as the host allows and the same engagement "
        "for the same seed (embedded mock only); with vehicles.connect, the SITL's speedup "
        "to start from: the bridge follows the vehicles' clock (time_boot_ms)",
    )
    rate_hz: float | None = Field(
        default=None, gt=0, le=1000, allow_inf_nan=False,
        description="control rate (default: 1 / the scenario's dt_s, the policy's rate)",
    )
    record_dir: Path | None = Field(
        default=None, description="write the .tlog, result.json and trajectory.png here"
    )
    vehicles: VehiclesSpec = Field(default_factory=VehiclesSpec)
    safety: SafetyConfig = Field(default_factory=SafetyConfig)
    faults: FaultConfig = Field(
        default_factory=FaultConfig,
        description="what the embedded mock injects; refused with real links",
    )

    @model_validator(mode="after")
    def _consistent(self) -> EngagementSpec:
        problems: list[tuple[str, str]] = []
        if not self.vehicles.embedded:
            if self.speedup == "max":
                problems.append((
                    "speedup",
                    "max (lockstep) needs the embedded mock SITL; with vehicles.connect the "
                    "bridge follows the vehicles' clock (a number: the SITL's speedup to "
                    "start from)",
                ))
            if self.faults.active:
                none = FaultConfig()
                given = [
                    k for k in FaultConfig.model_fields
                    if k != "seed" and getattr(self.faults, k) != getattr(none, k)
                ]
                problems += [
                    (
                        f"faults.{k}",
                        "faults are injected by the embedded mock SITL; they cannot be "
                        "used with vehicles.connect (real vehicles, --connect)",
                    )
                    for k in given
                ]
        if problems:
            raise SpecError(problems)
        return self

    # ------------------------------------------------------------------ building
    @classmethod
    def build(
        cls,
        data: Mapping[str, Any],
        *,
        base: EngagementSpec | Mapping[str, Any] | None = None,
    ) -> EngagementSpec:
        """``data`` (the spec's shape, partial) over ``base`` (a spec, or the defaults),
        validated; every problem a :class:`SpecError`."""
        if isinstance(base, EngagementSpec):
            base = base.model_dump(exclude_unset=True)
        merged = deep_merge(base or {}, data)
        try:
            return cls.model_validate(merged)
        except ValidationError as exc:
            raise SpecError(problems_of(exc)) from None

    # ------------------------------------------------------------------ resolving
    def resolve(self, scenario: Scenario | None = None) -> Engagement:
        """The engagement to fly: scenario loaded (or the one given), roster, signing
        key, safety and faults checked against the scenario's arena and vehicles."""
        from swarmcore import ScenarioError, load_scenario
        from swarmctl.registry import default_roster

        if scenario is None:
            try:
                scenario = load_scenario(self.scenario)
            except ScenarioError as exc:
                raise SpecError([("scenario", str(exc))]) from None
        veh = self.vehicles
        d_p, d_t = default_roster(scenario)
        p_ids, t_ids = list(veh.pursuers or d_p), list(veh.targets or d_t)
        problems: list[tuple[str, str]] = []
        if len(p_ids) != scenario.n_pursuers:
            problems.append((
                "vehicles.pursuers",
                f"scenario {scenario.name} flies {scenario.n_pursuers} pursuers; got "
                f"{len(p_ids)} system id(s)",
            ))
        if len(t_ids) != scenario.n_evaders:
            problems.append((
                "vehicles.targets",
                f"scenario {scenario.name} flies {scenario.n_evaders} target(s); got "
                f"{len(t_ids)} system id(s)",
            ))
        if veh.adsb_icao is not None and len(veh.adsb_icao) != scenario.n_evaders:
            problems.append((
                "vehicles.adsb_icao",
                f"scenario {scenario.name} flies {scenario.n_evaders} target(s); got "
                f"{len(veh.adsb_icao)} ICAO address(es)",
            ))
        try:
            self.safety.check(scenario)
        except SafetySettingError as exc:
            problems.append((f"safety.{exc.key}", exc.problem))
        problems += _fault_roster_problems(self.faults, scenario, d_p, d_t)
        key = None
        if veh.signing_key_file is not None:
            from swarmcore.signing import SigningKeyError, load_key

            try:
                key = load_key(veh.signing_key_file)
            except SigningKeyError as exc:
                problems.append(("vehicles.signing_key_file", exc.problem))
        if problems:
            raise SpecError(problems)
        adsb_icao = None
        if veh.adsb:
            from swarmctl.adsb import mock_icao

            adsb_icao = list(veh.adsb_icao or mock_icao(scenario.n_evaders))
        return Engagement(
            spec=self,
            scenario=scenario,
            pursuer_ids=p_ids,
            target_ids=t_ids,
            adsb_icao=adsb_icao,
            signing_key=key,
            faults=self.faults if self.faults.active else None,
            policy=self.policy or default_policy(scenario.name)[0],
        )


def problems_of(exc: ValidationError) -> list[tuple[str, str]]:
    """pydantic's errors as problems; a :class:`SpecError` raised by a nested model's
    validator arrives wrapped, and is unwrapped so its own field paths survive (under
    the path of the model that raised it)."""
    out: list[tuple[str, str]] = []
    for err in exc.errors():
        inner = (err.get("ctx") or {}).get("error")
        if isinstance(inner, SpecError):
            at = ".".join(str(p) for p in err["loc"])
            out += [(".".join(x for x in (at, f) if x), p) for f, p in inner.problems]
        else:
            out += describe_validation(ValidationError.from_exception_data(
                exc.title, [err]  # type: ignore[list-item]
            ))
    return out


def _fault_roster_problems(
    faults: FaultConfig, scenario: Scenario, p_ids: list[int], t_ids: list[int]
) -> list[tuple[str, str]]:
    """Every system id a fault names must be one of the embedded mock's vehicles, and
    refused modes a pursuer's."""

    def span(ids: list[int]) -> str:
        return f"{ids[0]}..{ids[-1]}" if len(ids) > 1 else str(ids[0])

    pursuers = f"pursuers {span(p_ids)}"
    every = f"{pursuers}, targets {span(t_ids)}"
    out = []
    for key, ids, allowed, what in (
        ("kill", {w.system_id for w in faults.kill}, {*p_ids, *t_ids}, every),
        ("gps_glitch", {g.system_id for g in faults.gps_glitch}, {*p_ids, *t_ids}, every),
        ("refuse_modes", set(faults.refuse_modes), set(p_ids), pursuers),
    ):
        unknown = sorted(ids - allowed)
        if unknown:
            out.append((
                f"faults.{key}",
                f"no such vehicle in {scenario.name}'s embedded mock: system id(s) "
                f"{unknown} (it flies {what})",
            ))
    return out


def default_policy(scenario_name: str) -> tuple[str, str]:
    """``brnn`` when a checkpoint ships for the scenario, else ``heuristic`` (and why):
    the default of ``engage``, ``serve`` and a start request alike."""
    try:
        from policy.learned import shipped_checkpoint

        if shipped_checkpoint("brnn", scenario_name) is not None:
            return "brnn", "the shipped brnn checkpoint"
    except ImportError:
        pass
    return (
        "heuristic",
        f"no brnn checkpoint ships for {scenario_name}: flying the rule-based pursuer",
    )


@dataclass(frozen=True)
class Engagement:
    """A spec resolved against its scenario: everything :func:`~swarmctl.flight.fly`
    needs but the policy object (``policy`` is its name, the default filled in)."""

    spec: EngagementSpec
    scenario: Scenario
    pursuer_ids: list[int]
    target_ids: list[int]
    adsb_icao: list[int] | None
    signing_key: bytes | None
    faults: FaultConfig | None
    policy: str

    @property
    def embedded(self) -> bool:
        return self.spec.vehicles.embedded

    @property
    def safety(self) -> SafetyConfig:
        return self.spec.safety

    @property
    def rate_hz(self) -> float | None:
        return self.spec.rate_hz
