"""Request and response bodies of the REST API (they make the OpenAPI schema)."""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, create_model, model_validator

from swarmcore.faults import FaultConfig
from swarmctl.safety import SafetyConfig
from swarmctl.spec import EngagementSpec, Speedup, VehiclesSpec

__all__ = [
    "EngagementInfo",
    "ErrorBody",
    "EventInfo",
    "Health",
    "PolicyInfo",
    "StartEngagement",
    "StatusInfo",
    "SwapInfo",
    "VehicleInfo",
]


def service_version() -> str:
    """The installed distribution's version (``swarmctl.__version__`` is not always loaded)."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("swarmctl")
    except PackageNotFoundError:
        return "unknown"


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid")


class ErrorBody(_Model):
    """Every 4xx from this API: a machine-readable code and the specific reason."""

    error: str = Field(description="machine-readable code, e.g. non_finite_weights")
    reason: str = Field(description="what exactly was wrong")


class Health(_Model):
    status: Literal["ok"] = "ok"
    version: str


class EventInfo(_Model):
    t_s: float = Field(description="engagement time of the event, s")
    t_run_s: float = Field(default=0.0, description="vehicle time since the start-up, s")
    kind: str
    sysid: int | None
    text: str


class EngagementInfo(_Model):
    state: Literal["idle", "starting", "running", "stopping", "finished"]
    scenario: str | None = Field(default=None, description="scenario label, name@vversion")
    policy: str | None = Field(default=None, description="name of the policy flying")
    started_at_unix_s: float | None = None
    t_engagement_s: float | None = Field(default=None, description="time since engaging, s")
    outcome: str | None = Field(default=None, description="captured, escaped, timeout, aborted")
    reason: str | None = None
    events: list[EventInfo] = Field(default_factory=list, description="the most recent events")


#: What a start request may change of serve's ``[vehicles]``: how this engagement
#: starts, never which links it flies or whether real vehicles may be armed.
REQUEST_VEHICLE_KEYS = (
    "takeoff", "grounded", "deploy_tolerance_m", "autopilot", "adsb", "adsb_icao",
    "dynamics", "v_top_m_s", "drag_ff",
)
#: Keys only swarmctl.toml sets (a request naming one is refused, 422)
SERVICE_ONLY_KEYS = ("connect", "live", "pursuers", "targets", "signing_key_file")

def _optional(annotation: Any) -> Any:
    return annotation | None


VehiclesOverrides: type[BaseModel] = create_model(  # the same fields as VehiclesSpec's
    "VehiclesOverrides",
    __config__=ConfigDict(extra="forbid"),
    **{  # type: ignore[call-overload]
        k: (
            _optional(VehiclesSpec.model_fields[k].annotation),
            Field(default=None, description=VehiclesSpec.model_fields[k].description),
        )
        for k in REQUEST_VEHICLE_KEYS
    },
)


def _spec_field(name: str) -> Any:
    f = EngagementSpec.model_fields[name]
    return Field(default=None, description=f"{f.description} (default: serve's)")


class StartEngagement(_Model):
    """A start request: any key of the engagement spec (``swarmctl engage``'s options,
    ``swarmctl.toml``'s sections) over serve's configuration, for this engagement only;
    validated as the spec is, against the scenario's arena (400 names the key)."""

    scenario: str | None = _spec_field("scenario")
    policy: str | None = _spec_field("policy")
    seed: int | None = Field(default=None, ge=0, description="deployment seed (and the mock's)")
    speedup: Speedup | None = _spec_field("speedup")
    rate_hz: float | None = _spec_field("rate_hz")
    vehicles: VehiclesOverrides | None = Field(
        default=None,
        description="how this engagement starts: "
        + ", ".join(REQUEST_VEHICLE_KEYS)
        + " (links, live and the roster are serve's configuration)",
    )
    safety: SafetyConfig | None = Field(
        default=None,
        description="safety layer settings of this engagement: the keys given replace "
        "serve's [safety] ones; checked against the scenario's arena (400 names the key "
        "and its bound)",
    )
    faults: FaultConfig | None = Field(
        default=None,
        description="what the embedded mock injects in this engagement: the keys given "
        'replace serve\'s [faults] ones (e.g. {"loss_pct": 10, "kill": ["2@10-20"]}); '
        "refused (400) when serve flies real vehicles",
    )

    @model_validator(mode="before")
    @classmethod
    def _service_only(cls, data: Any) -> Any:
        veh = data.get("vehicles") if isinstance(data, dict) else None
        if isinstance(veh, dict):
            fixed = [k for k in SERVICE_ONLY_KEYS if k in veh]
            if fixed:
                raise ValueError(
                    f"vehicles.{fixed[0]} is serve's configuration (swarmctl.toml "
                    "[vehicles]); a start request cannot change it"
                )
        return data

    def overrides(self) -> dict[str, Any]:
        """The keys this request set, in the spec's shape (what overlays serve's)."""
        return self.model_dump(exclude_unset=True, exclude_none=True)


class StatusInfo(_Model):
    engagement: EngagementInfo
    loop: dict[str, Any] | None = Field(
        default=None,
        description="tick statistics: rate_hz, ticks, deadline_misses, latency_ms_p50/p99, "
        "jitter_ms_p99, policy_errors, setpoints_sent, safety (its settings in effect and "
        "the corrections counted); null before the first engagement, then the latest one's",
    )
    policy_id: str
    policy_applied: bool = Field(
        description="false between a swap and the next tick boundary that flies it"
    )
    swaps: int
    mqtt: dict[str, Any] | None = None
    uptime_s: float


class VehicleInfo(_Model):
    sysid: int
    role: Literal["pursuer", "evader"]
    seen: bool = Field(description="a heartbeat has bound this system id")
    autopilot: str | None = None
    mode: str | None = None
    armed: bool | None = None
    in_team: bool | None = None
    released: bool | None = None
    pos_enu_m: list[float] | None = None
    vel_enu_m_s: list[float] | None = None
    position_age_s: float | None = None


class SwapInfo(_Model):
    action: Literal["swap", "rollback"]
    t_unix_s: float
    from_id: str
    to_id: str
    tick: int | None = Field(description="controller tick count when the swap was requested")


class PolicyInfo(_Model):
    id: str = Field(description="sha256 of the checkpoint file, or builtin:<name>")
    name: str
    source: Literal["builtin", "upload", "file"]
    metadata: dict[str, Any]
    loaded_at_unix_s: float
    previous_id: str | None = Field(default=None, description="what a rollback would restore")
    history: list[SwapInfo] = Field(default_factory=list)
