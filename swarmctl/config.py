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
    field_validator,
)
from pydantic_settings import BaseSettings, PydanticBaseSettingsSource, SettingsConfigDict

from policy.checkpoint import MAX_CHECKPOINT_BYTES
from swarmcore.faults import FaultConfig
from swarmctl.errors import SwarmctlError
from swarmctl.safety import SafetyConfig
from swarmctl.spec import EngagementSpec, Speedup, VehiclesSpec, problems_of

__all__ = [
    "ApiSettings",
    "ConfigError",
    "EngagementSettings",
    "MqttSettings",
    "SafetySettings",
    "ServeSettings",
    "VehiclesSettings",
    "load_config",
    "toml_name",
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


#: ``[vehicles]``: the engagement spec's own model (links or the embedded mock, roster,
#: take-off, signing); ``[safety]`` and ``[faults]`` are the spec's too.
VehiclesSettings = VehiclesSpec
SafetySettings = SafetyConfig


class EngagementSettings(_Section):
    """``[engagement]``: the spec's own keys (the default of every engagement) and
    ``autostart``, the one key that is serve's alone."""

    scenario: str = EngagementSpec.model_fields["scenario"]  # type: ignore[assignment]
    policy: str | None = EngagementSpec.model_fields["policy"]  # type: ignore[assignment]
    seed: int = EngagementSpec.model_fields["seed"]  # type: ignore[assignment]
    speedup: Speedup = EngagementSpec.model_fields["speedup"]  # type: ignore[assignment]
    rate_hz: float | None = EngagementSpec.model_fields["rate_hz"]  # type: ignore[assignment]
    record_dir: Path | None = EngagementSpec.model_fields["record_dir"]  # type: ignore[assignment]
    autostart: bool = Field(default=False, description="start one engagement when serve starts")


class ServeSettings(BaseSettings):
    """Everything ``swarmctl serve`` reads."""

    model_config = SettingsConfigDict(
        env_prefix="SWARMCTL_", env_nested_delimiter="__", extra="forbid", case_sensitive=False
    )

    api: ApiSettings = Field(default_factory=ApiSettings)
    mqtt: MqttSettings = Field(default_factory=MqttSettings)
    vehicles: VehiclesSpec = Field(default_factory=VehiclesSpec)
    engagement: EngagementSettings = Field(default_factory=EngagementSettings)
    safety: SafetyConfig = Field(default_factory=SafetyConfig)
    faults: FaultConfig = Field(
        default_factory=FaultConfig,
        description="what the embedded mock SITL injects; refused with vehicles.connect",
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

    def spec(self) -> EngagementSpec:
        """The engagement spec these settings describe (every engagement's default);
        a :class:`~swarmctl.spec.SpecError` names its keys as this file writes them
        (:func:`toml_name`)."""
        eng = self.engagement.model_dump(exclude_unset=True, exclude={"autostart"})
        return EngagementSpec.build(
            eng
            | {
                "vehicles": self.vehicles.model_dump(exclude_unset=True),
                "safety": self.safety.model_dump(exclude_unset=True),
                "faults": self.faults.model_dump(exclude_unset=True),
            }
        )

    @property
    def token(self) -> str | None:
        return self.api.token.get_secret_value() if self.api.token is not None else None


def toml_name(field: str) -> str:
    """A spec field as ``swarmctl.toml`` writes it: the spec's own keys live in
    ``[engagement]``, its sections are the file's."""
    if not field:
        return "(top level)"
    head = field.split(".", 1)[0]
    return field if head in ("vehicles", "safety", "faults") else f"engagement.{field}"


def _describe(exc: ValidationError) -> list[str]:
    out = []
    for field, msg in problems_of(exc):
        if msg.startswith("unknown key"):
            msg = "unknown key (check its spelling; see deploy/swarmctl.toml)"
        out.append(f"{field or '(top level)'}: {msg}")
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
