"""Scenarios: every constant of the world, with its unit in its name, from a TOML file.

A scenario is data, validated by pydantic: unknown keys are rejected and every error
names the file, the field and the problem. Built-in scenarios ship as TOML files beside
this module; ``load_scenario`` takes a built-in name or the path of a user's own file,
so operators fly their own team sizes, arenas and geodetic origins.

The built-in files are *frozen* after calibration (see ``docs/calibration.md``): they
carry a ``version`` that every checkpoint records, and they are never tuned after seeing
learned-policy results.
"""

from __future__ import annotations

import math
import tomllib
from importlib import resources
from pathlib import Path
from typing import Literal, get_args

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from swarmcore.errors import ScenarioError

__all__ = [
    "EVADERS",
    "EVADER_STRATEGIES",
    "LEARNED_EVADER",
    "ArenaConfig",
    "CaptureConfig",
    "DeploymentConfig",
    "EvaderConfig",
    "OriginConfig",
    "PursuerConfig",
    "Scenario",
    "TeamsConfig",
    "TimingConfig",
    "builtin_scenarios",
    "load_scenario",
]


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class TeamsConfig(_Section):
    pursuers: int = Field(ge=1, le=512, description="number of pursuer UAVs")
    evaders: int = Field(ge=1, le=64, description="number of evader UAVs (targets)")


class ArenaConfig(_Section):
    """The restricted zone: a vertical cylinder about the ENU origin."""

    radius_m: float = Field(gt=0, description="horizontal radius; an evader beyond it has escaped")
    alt_min_m: float = Field(ge=0, description="floor: no vehicle flies below it (terrain)")
    alt_max_m: float = Field(gt=0, description="ceiling: no vehicle flies above it")

    @model_validator(mode="after")
    def _band(self) -> ArenaConfig:
        if self.alt_max_m <= self.alt_min_m:
            raise ValueError("alt_max_m must be above alt_min_m")
        return self


class OriginConfig(_Section):
    """Geodetic origin of the ENU world frame (the arena centre on the ground)."""

    lat_deg: float = Field(ge=-90, le=90)
    lon_deg: float = Field(ge=-180, le=180)
    alt_m: float = Field(ge=-500, le=9000, description="WGS-84 ellipsoid height of the origin")


class TimingConfig(_Section):
    dt_s: float = Field(gt=0, le=1.0, description="world step and control period")
    max_time_s: float = Field(gt=0, description="an episode not resolved by then is a timeout")

    @property
    def max_steps(self) -> int:
        return math.ceil(self.max_time_s / self.dt_s - 1e-9)


class _VehicleConfig(_Section):
    v_max_m_s: float = Field(gt=0, description="speed limit")
    n_max: float = Field(gt=1.0, le=10.0, description="maximum load factor (thrust / weight)")
    tilt_max_deg: float = Field(gt=0, le=89, description="largest thrust tilt from vertical")
    attitude_tau_s: float = Field(gt=0, le=5, description="first-order attitude lag")
    accel_sigma_m_s2: float = Field(ge=0, description="std of the Gaussian acceleration noise")


class PursuerConfig(_VehicleConfig):
    hover_thrust: float = Field(
        default=0.5,
        gt=0,
        lt=1,
        description="normalised collective thrust that hovers (MPC_THR_HOVER)",
    )


#: The evader library (``swarmcore.evader``): ``threat`` is the calibrated default;
#: ``learned`` flies a network (``BatchedWorld(evader_policy=...)``, ``policy.evader_net``).
EvaderStrategy = Literal["threat", "straight", "hover", "zigzag", "learned"]
#: Every evader a scenario or ``eval --evader`` may name.
EVADERS: tuple[str, ...] = get_args(EvaderStrategy)
#: The evader whose actions come from a network rather than from the world's own rules.
LEARNED_EVADER = "learned"
#: The scripted strategies: the world flies them with nothing but the scenario.
EVADER_STRATEGIES: tuple[str, ...] = tuple(e for e in EVADERS if e != LEARNED_EVADER)


class EvaderConfig(_VehicleConfig):
    """The evaders: their vehicle, and the threat-based evasion strategy (paper Table 1,
    decided in DESIGN.md) or another strategy of the library (``strategy``)."""

    strategy: EvaderStrategy = Field(
        default="threat",
        description="threat (calibrated default), straight (cruise to the exit, hover there), "
        "hover (hold the spawn point), zigzag (full-speed legs either side of the exit course), "
        "learned (a trained network: policy.evader_net)",
    )
    zigzag_angle_deg: float = Field(
        default=45.0, ge=0, le=90, description="zigzag only: leg angle off the exit course"
    )
    zigzag_period_s: float = Field(
        default=8.0, gt=0, description="zigzag only: time of one leg (a full weave is two)"
    )

    cruise_speed_m_s: float = Field(gt=0, description="speed toward the exit at low threat")
    threat_medium_m: float = Field(gt=0, description="nearest pursuer closer than this: flee")
    threat_high_m: float = Field(gt=0, description="nearest pursuer closer than this: break turn")
    exit_bias: float = Field(ge=0, description="weight of the exit direction when fleeing")
    break_away_deg: float = Field(
        ge=0, le=90, description="break turn direction, from perpendicular to the LOS toward away"
    )
    jink_amplitude: float = Field(ge=0, le=2, description="vertical jink, fraction of the break")
    jink_period_s: float = Field(gt=0, description="period of the vertical jink")
    velocity_gain_1_s: float = Field(gt=0, description="velocity-loop gain of the evader")

    @model_validator(mode="after")
    def _thresholds(self) -> EvaderConfig:
        if self.threat_high_m >= self.threat_medium_m:
            raise ValueError("threat_high_m must be below threat_medium_m")
        if self.cruise_speed_m_s > self.v_max_m_s:
            raise ValueError("cruise_speed_m_s must not exceed v_max_m_s")
        return self


class CaptureConfig(_Section):
    radius_m: float = Field(gt=0, description="capture radius of one pursuer")
    count: int = Field(ge=1, description="pursuers needed inside the radius at the same time")


class DeploymentConfig(_Section):
    """Initial positions; every draw comes from the world's own seeded generator."""

    kind: Literal["fan", "encircle"] = Field(
        description="fan: an arc of pursuers about the evaders' path; encircle: a regular "
        "polygon of pursuers centred on the evaders"
    )
    range_m: float = Field(gt=0, description="distance of the pursuers from the evaders' centroid")
    bearing_deg: float = Field(
        default=0.0, description="fan only: arc centre relative to the evaders' exit (0 = ahead)"
    )
    spread_deg: float = Field(default=90.0, ge=0, le=360, description="fan only: arc width")
    position_jitter_m: float = Field(ge=0, description="std of the pursuers' horizontal jitter")
    pursuer_alt_m: float = Field(gt=0, description="pursuers' mean deployment altitude")
    evader_alt_m: float = Field(gt=0, description="evaders' mean start altitude")
    alt_jitter_m: float = Field(ge=0, description="std of every start altitude")
    evader_spawn_radius_m: float = Field(
        ge=0, description="evaders' centroid: uniform in this disc"
    )
    evader_separation_m: float = Field(ge=0, description="distance between evaders (several)")
    exit_spread_deg: float = Field(ge=0, le=180, description="spread of several evaders' exits")


class Scenario(_Section):
    """One engagement: teams, arena, mobility, evader strategy, capture rule, deployment."""

    name: str = Field(min_length=1, max_length=64, pattern=r"^[A-Za-z0-9._-]+$")
    version: int = Field(ge=1, description="bumped whenever a frozen parameter changes")
    description: str = ""
    teams: TeamsConfig
    arena: ArenaConfig
    origin: OriginConfig
    timing: TimingConfig
    pursuer: PursuerConfig
    evader: EvaderConfig
    capture: CaptureConfig
    deployment: DeploymentConfig
    paper: dict[str, float] = Field(
        default_factory=dict,
        description="the paper's reported figures for this scenario, for side-by-side tables",
    )

    @model_validator(mode="after")
    def _consistent(self) -> Scenario:
        if self.capture.count > self.teams.pursuers:
            raise ValueError(
                f"capture.count ({self.capture.count}) exceeds teams.pursuers "
                f"({self.teams.pursuers}): no evader could ever be captured"
            )
        for key in ("pursuer_alt_m", "evader_alt_m"):
            alt = getattr(self.deployment, key)
            if not self.arena.alt_min_m <= alt <= self.arena.alt_max_m:
                raise ValueError(f"deployment.{key} ({alt}) is outside the arena's altitude band")
        if self.deployment.evader_spawn_radius_m >= self.arena.radius_m:
            raise ValueError("deployment.evader_spawn_radius_m must be inside arena.radius_m")
        return self

    @property
    def n_pursuers(self) -> int:
        return self.teams.pursuers

    @property
    def n_evaders(self) -> int:
        return self.teams.evaders

    @property
    def label(self) -> str:
        """``name@vversion``: what checkpoints and results record."""
        return f"{self.name}@v{self.version}"

    @classmethod
    def from_toml(cls, text: str, source: str | Path = "<string>") -> Scenario:
        try:
            data = tomllib.loads(text)
        except tomllib.TOMLDecodeError as exc:
            raise ScenarioError(source, [f"not valid TOML: {exc}"]) from exc
        try:
            return cls.model_validate(data)
        except ValidationError as exc:
            raise ScenarioError(source, _describe(exc)) from exc

    def to_toml(self) -> str:
        """The scenario as TOML (used to ship it inside results and checkpoints)."""
        return _dump_toml(self.model_dump())


def _describe(exc: ValidationError) -> list[str]:
    problems = []
    for err in exc.errors():
        field = ".".join(str(p) for p in err["loc"]) or "(top level)"
        msg = err["msg"]
        if err["type"] == "extra_forbidden":
            msg = "unknown key (not a scenario parameter; check its spelling)"
        elif err["type"] == "missing":
            msg = "required key is missing"
        problems.append(f"{field}: {msg}")
    return problems


def _dump_toml(data: dict[str, object]) -> str:
    scalars = {k: v for k, v in data.items() if not isinstance(v, dict)}
    tables = {k: v for k, v in data.items() if isinstance(v, dict)}
    lines = [f"{k} = {_toml_value(v)}" for k, v in scalars.items()]
    for name, table in tables.items():
        lines.append(f"\n[{name}]")
        lines.extend(f"{k} = {_toml_value(v)}" for k, v in table.items())
    return "\n".join(lines) + "\n"


def _toml_value(value: object) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int | float):
        return repr(value)
    text = str(value).replace("\\", "\\\\").replace('"', '\\"')
    return f'"{text}"'


_BUILTIN_PACKAGE = "swarmcore.scenarios"


def builtin_scenarios() -> list[str]:
    """Names of the scenarios shipped with the package, sorted."""
    root = resources.files(_BUILTIN_PACKAGE)
    return sorted(p.name.removesuffix(".toml") for p in root.iterdir() if p.name.endswith(".toml"))


def load_scenario(name_or_path: str | Path) -> Scenario:
    """A built-in scenario by name (``5v2``) or a user's TOML file by path."""
    text_name = str(name_or_path)
    if text_name in builtin_scenarios():
        res = resources.files(_BUILTIN_PACKAGE).joinpath(f"{text_name}.toml")
        return Scenario.from_toml(res.read_text(encoding="utf-8"), source=f"built-in {text_name}")
    path = Path(name_or_path)
    if path.suffix == ".toml" or path.exists():
        try:
            text = path.read_text(encoding="utf-8")
        except OSError as exc:
            raise ScenarioError(path, [f"cannot read the file: {exc.strerror}"]) from exc
        return Scenario.from_toml(text, source=path)
    known = ", ".join(builtin_scenarios())
    raise ScenarioError(
        text_name, [f"no built-in scenario of that name (built in: {known}) and no such file"]
    )
