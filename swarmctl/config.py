"""``swarmctl.toml``: the configuration of ``swarmctl serve``, one model per subsystem.

Precedence, highest first: command-line options, environment variables, the file, the
defaults. Environment variables are ``SWARMCTL_<SECTION>__<KEY>`` (``SWARMCTL_API__PORT=9000``,
``SWARMCTL_MQTT__URL=mqtt://broker:1883``); ``SWARMCTL_TOKEN`` is the API token's
short form. Unknown keys in the file are rejected with the key named, so a typo never
silently falls back to a default. ``deploy/swarmctl.toml`` is a commented example.
"""

from __future__ import annotations

import os
import tomllib
from pathlib import Path
from typing import Any

from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    SecretStr,
    ValidationError,
    ValidationInfo,
    field_validator,
)
from pydantic_settings import BaseSettings, PydanticBaseSettingsSource, SettingsConfigDict

from policy.checkpoint import MAX_CHECKPOINT_BYTES
from swarmcore.faults import FaultConfig
from swarmctl.errors import SwarmctlError
from swarmctl.safety import SafetyConfig, SafetySettingError

__all__ = [
    "ApiSettings",
    "ConfigError",
    "EngagementSettings",
    "MqttSettings",
    "SafetySettings",
    "ServeSettings",
    "VehiclesSettings",
    "load_config",
]


class ConfigError(SwarmctlError):
    """The configuration cannot be used; ``source`` names it, ``problems`` lists each."""

    def __init__(self, source: str, problems: list[str]) -> None:
        self.source = source
        self.problems = problems
        lines = "\n".join(f"  - {p}" for p in problems)
        super().__init__(f"invalid configuration {source}:\n{lines}")


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid")


class ApiSettings(_Section):
    host: str = Field(default="127.0.0.1", description="bind address of the REST API")
    port: int = Field(default=8080, ge=0, le=65535, description="REST port (0: any free port)")
    token: SecretStr | None = Field(
        default=None, description="bearer token for mutating calls; required off loopback"
    )
    max_upload_bytes: int = Field(
        default=MAX_CHECKPOINT_BYTES, ge=1024, le=MAX_CHECKPOINT_BYTES,
        description="largest accepted checkpoint upload",
    )
    enabled: bool = Field(default=True, description="serve the REST API at all")


class MqttSettings(_Section):
    url: str | None = Field(default=None, description="mqtt://HOST[:PORT]; unset: no MQTT")
    fleet: str = Field(
        default="default", pattern=r"^[A-Za-z0-9._-]+$", description="topic prefix swarmctl/<fleet>"
    )
    state_rate_hz: float = Field(default=2.0, gt=0, le=100, description="per-vehicle state rate")
    queue_size: int = Field(default=1000, ge=1, le=1_000_000, description="outgoing queue bound")

    @field_validator("url")
    @classmethod
    def _url(cls, v: str | None) -> str | None:
        if v is not None:
            from swarmctl.mqtt import parse_mqtt_url

            parse_mqtt_url(v)  # MqttUrlError is a ValueError: pydantic reports it
        return v


class VehiclesSettings(_Section):
    connect: list[str] = Field(
        default_factory=list,
        description="MAVLink URLs (udpin:/udpout:/tcp:); empty: fly the embedded mock SITL",
    )
    live: bool = Field(default=False, description="allow arming and mode changes of real vehicles")
    pursuers: list[int] | None = Field(default=None, description="pursuer system ids")
    targets: list[int] | None = Field(default=None, description="target system ids")
    takeoff: bool = Field(default=False, description="arm and take off grounded pursuers")
    signing_key_file: Path | None = Field(
        default=None, description="MAVLink 2 signing key file (also given to the embedded mock)"
    )


class EngagementSettings(_Section):
    scenario: str = Field(default="5v2", description="scenario of engagements started without one")
    policy: str = Field(default="heuristic", description="policy at start: heuristic, brnn, a path")
    speedup: float = Field(default=1.0, gt=0, le=1000, description="simulated time (mock only)")
    rate_hz: float | None = Field(default=None, gt=0, le=1000, description="default: 1/dt_s")
    autostart: bool = Field(default=False, description="start one engagement when serve starts")
    record_dir: Path | None = Field(
        default=None, description="a flight record (tlog, result, trajectory) per engagement here"
    )


_SAFE = SafetyConfig()


class SafetySettings(_Section):
    """The safety layer between the policy and the links (:mod:`swarmctl.safety`).

    Each value is checked on its own here; against the arena (a fence at most half its
    radius inside the wall, ...) when ``serve`` starts and when an engagement starts.
    """

    enabled: bool = Field(
        default=_SAFE.enabled, description="false: no geofence, no separation (warned loudly)"
    )
    fence_margin_m: float = Field(
        default=_SAFE.fence_margin_m, description="geofence this far inside the arena's wall"
    )
    vertical_margin_m: float = Field(
        default=_SAFE.vertical_margin_m, description="and above its floor, below its ceiling"
    )
    min_separation_m: float = Field(
        default=_SAFE.min_separation_m, description="closest two pursuers may come (0: off)"
    )
    reaction_s: float = Field(
        default=_SAFE.reaction_s, description="flight before a correction bites (<= 5 s)"
    )
    horizon_s: float = Field(
        default=_SAFE.horizon_s, description="near misses predicted this far ahead (<= 30 s)"
    )

    @field_validator(
        "fence_margin_m", "vertical_margin_m", "min_separation_m", "reaction_s", "horizon_s"
    )
    @classmethod
    def _usable(cls, v: float, info: ValidationInfo) -> float:
        try:
            return SafetyConfig.check_value(str(info.field_name), v)
        except SafetySettingError as exc:
            raise ValueError(exc.problem) from None

    def to_config(self) -> SafetyConfig:
        return SafetyConfig(**self.model_dump())


class ServeSettings(BaseSettings):
    """Everything ``swarmctl serve`` reads."""

    model_config = SettingsConfigDict(
        env_prefix="SWARMCTL_", env_nested_delimiter="__", extra="forbid", case_sensitive=False
    )

    api: ApiSettings = Field(default_factory=ApiSettings)
    mqtt: MqttSettings = Field(default_factory=MqttSettings)
    vehicles: VehiclesSettings = Field(default_factory=VehiclesSettings)
    engagement: EngagementSettings = Field(default_factory=EngagementSettings)
    safety: SafetySettings = Field(default_factory=SafetySettings)
    faults: FaultConfig = Field(
        default_factory=FaultConfig,
        description="what the embedded mock SITL injects (sitl_mock.mavlink.faults); "
        "refused with vehicles.connect",
    )

    @classmethod
    def settings_customise_sources(
        cls,
        settings_cls: type[BaseSettings],
        init_settings: PydanticBaseSettingsSource,
        env_settings: PydanticBaseSettingsSource,
        dotenv_settings: PydanticBaseSettingsSource,
        file_secret_settings: PydanticBaseSettingsSource,
    ) -> tuple[PydanticBaseSettingsSource, ...]:
        # The file's values arrive as init kwargs; the environment overrides them.
        return (env_settings, init_settings)

    @property
    def token(self) -> str | None:
        return self.api.token.get_secret_value() if self.api.token is not None else None


def _describe(exc: ValidationError) -> list[str]:
    out = []
    for err in exc.errors():
        field = ".".join(str(p) for p in err["loc"]) or "(top level)"
        msg = str(err["msg"]).removeprefix("Value error, ")
        if err["type"] == "extra_forbidden":
            msg = "unknown key (check its spelling; see deploy/swarmctl.toml)"
        out.append(f"{field}: {msg}")
    return out


def load_config(path: str | Path | None = None, **overrides: Any) -> ServeSettings:
    """The file (optional), then the environment, then ``overrides`` (CLI), validated."""
    source = str(path) if path is not None else "(defaults and environment)"
    data: dict[str, Any] = {}
    if path is not None:
        try:
            data = tomllib.loads(Path(path).read_text(encoding="utf-8"))
        except OSError as exc:
            raise ConfigError(source, [f"cannot read the file: {exc.strerror}"]) from exc
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(source, [f"not valid TOML: {exc}"]) from exc
    try:
        settings = ServeSettings(**data)
        token = os.environ.get("SWARMCTL_TOKEN")
        if token and os.environ.get("SWARMCTL_API__TOKEN") is None:
            settings.api.token = SecretStr(token)
        for dotted, value in overrides.items():
            if value is None:
                continue
            section, key = dotted.split(".", 1)
            sec = getattr(settings, section)
            merged = {**sec.model_dump(), key: value}
            setattr(settings, section, type(sec).model_validate(merged))
    except ValidationError as exc:
        raise ConfigError(source, _describe(exc)) from exc
    return settings
