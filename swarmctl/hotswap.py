"""Policy hot-swap: validate an uploaded checkpoint, swap it in at a tick boundary, roll back.

An upload arrives over the network, so nothing in it is trusted until every check below
has passed, in this order, each failure a :class:`HotSwapError` subclass with the
specific reason and the HTTP status it maps to:

1. size: above ``max_bytes`` -> :class:`UploadTooLarge` (413); empty -> :class:`NotSafetensors`;
2. format: a safetensors header (8-byte length, a JSON object) -> :class:`NotSafetensors` (400);
3. metadata schema: the ``swarmctl`` entry parses as :class:`CheckpointMeta` and has this
   code's format version -> :class:`BadMetadata` (422);
4. architecture: ``algo`` is a network this code builds -> :class:`UnknownArchitecture` (422);
5. compatibility with the running scenario: control period, observation layout (this
   code's feature names, an input width equal to the network's), every evader visible,
   team size (MADDPG), action limits; weights that fit the network ->
   :class:`IncompatiblePolicy` (409);
6. every weight finite -> :class:`NonFiniteWeights` (422);
7. a trial inference on the current observations (or, with no engagement running, on a
   fresh deployment of the scenario) giving ``(1, Np, 3)`` finite actions inside the
   pursuers' action bounds -> :class:`TrialInferenceFailed` (422).

Reading and validating run in a worker thread (``asyncio.to_thread``), never on the
tick; a valid policy goes to ``target.swap_policy`` (the controller flies it from the
next tick on, whole ticks only). The active policy is untouched by a failure. The
previous policy is kept for :meth:`PolicyManager.rollback`; every swap and rollback is
appended to a bounded history and handed to the ``on_change`` callback (the MQTT event).
"""

from __future__ import annotations

import asyncio
import hashlib
import json
import math
import struct
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Literal, Protocol

import torch
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from policy.base import Policy
from policy.checkpoint import CHECKPOINT_FORMAT, MAX_CHECKPOINT_BYTES, read_checkpoint
from policy.errors import CheckpointError, CheckpointIncompatible, CheckpointNonFinite
from policy.learned import LearnedPolicy
from policy.obs import ObsSpec
from policy.registry import resolve_policy
from swarmcore.scenario import Scenario
from swarmcore.world import BatchedWorld, TeamState, limits_of
from swarmctl.errors import SwarmctlError

__all__ = [
    "KNOWN_ALGOS",
    "BadMetadata",
    "CheckpointMeta",
    "HotSwapError",
    "IncompatiblePolicy",
    "NonFiniteWeights",
    "NotSafetensors",
    "NothingToRollBack",
    "PolicyManager",
    "PolicyRecord",
    "PolicyTarget",
    "SwapEntry",
    "TrialInferenceFailed",
    "UnknownArchitecture",
    "UploadTooLarge",
    "builtin_record",
    "fresh_deployment",
    "record_for",
    "validate_checkpoint",
]

KNOWN_ALGOS = ("brnn", "maddpg")
#: Slack on the action bounds in the trial inference (float32 rounding of the head).
_BOUND_TOL = 1e-4


class HotSwapError(SwarmctlError):
    """An upload (or a rollback) was refused; ``reason`` says why, ``status_code`` maps it."""

    status_code = 422
    code = "invalid_policy"

    def __init__(self, reason: str) -> None:
        self.reason = reason
        super().__init__(reason)


class UploadTooLarge(HotSwapError):
    status_code = 413
    code = "too_large"

    def __init__(self, size_bytes: int, max_bytes: int) -> None:
        self.size_bytes, self.max_bytes = size_bytes, max_bytes
        super().__init__(f"upload is {size_bytes} bytes, above the {max_bytes}-byte limit")


class NotSafetensors(HotSwapError):
    status_code = 400
    code = "not_safetensors"


class BadMetadata(HotSwapError):
    code = "bad_metadata"


class UnknownArchitecture(HotSwapError):
    code = "unknown_architecture"


class IncompatiblePolicy(HotSwapError):
    status_code = 409
    code = "incompatible"


class NonFiniteWeights(HotSwapError):
    code = "non_finite_weights"

    def __init__(self, tensor: str) -> None:
        self.tensor = tensor
        super().__init__(f"tensor {tensor!r} holds NaN or infinite values")


class TrialInferenceFailed(HotSwapError):
    code = "trial_inference_failed"


class NothingToRollBack(HotSwapError):
    status_code = 409
    code = "nothing_to_roll_back"

    def __init__(self) -> None:
        super().__init__("no previous policy to roll back to")


# ----------------------------------------------------------------- metadata schema
class _Meta(BaseModel):
    model_config = ConfigDict(extra="allow")


class ArchitectureMeta(_Meta):
    n_features: int = Field(ge=1, le=100_000)
    hidden: int = Field(ge=1, le=100_000)


class ActionMeta(_Meta):
    head: str
    low: list[float] = Field(min_length=3, max_length=3)
    high: list[float] = Field(min_length=3, max_length=3)
    n_max: float
    tilt_max_rad: float


class TeamsMeta(_Meta):
    pursuers: int = Field(ge=1, le=512)
    evaders: int = Field(ge=1, le=64)


class ScenarioMeta(_Meta):
    name: str
    version: int
    dt_s: float | None = None


class CheckpointMeta(_Meta):
    """The ``swarmctl`` metadata entry every flying checkpoint carries (policy/checkpoint.py)."""

    format: int
    algo: str
    architecture: ArchitectureMeta
    observation: dict[str, Any]
    action: ActionMeta
    teams: TeamsMeta
    scenario: ScenarioMeta


# ----------------------------------------------------------------- validation
def _check_header(data: bytes) -> dict[str, Any]:
    if len(data) < 8:
        raise NotSafetensors(f"{len(data)} bytes: too short to be a safetensors file")
    (n,) = struct.unpack("<Q", data[:8])
    if n > len(data) - 8:
        raise NotSafetensors(f"not safetensors: header claims {n} bytes, {len(data) - 8} follow")
    try:
        header = json.loads(data[8 : 8 + n].decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise NotSafetensors(f"not safetensors: the header is not JSON ({exc})") from exc
    if not isinstance(header, dict):
        raise NotSafetensors("not safetensors: the header is not a JSON object")
    meta = header.get("__metadata__") or {}
    raw = meta.get("swarmctl") if isinstance(meta, dict) else None
    if raw is None:
        raise BadMetadata("no swarmctl metadata in the header: not a swarmctl checkpoint")
    try:
        parsed = json.loads(raw)
    except (TypeError, json.JSONDecodeError) as exc:
        raise BadMetadata(f"the swarmctl metadata is not JSON ({exc})") from exc
    if not isinstance(parsed, dict):
        raise BadMetadata("the swarmctl metadata is not a JSON object")
    return parsed


def _check_meta(raw: dict[str, Any], scenario: Scenario, period_s: float) -> CheckpointMeta:
    algo = raw.get("algo")
    if isinstance(algo, str) and algo.startswith("evader"):
        # Shipped beside the pursuers' (policy/checkpoints/evader-*): say what it is.
        raise UnknownArchitecture(
            f"{algo!r} is an evader network (swarmctl eval --evader learned "
            f"--evader-checkpoint PATH); the pursuers fly {', '.join(KNOWN_ALGOS)}"
        )
    try:
        meta = CheckpointMeta.model_validate(raw)
    except ValidationError as exc:
        problems = "; ".join(
            f"{'.'.join(str(p) for p in e['loc'])}: {e['msg']}" for e in exc.errors()
        )
        raise BadMetadata(f"metadata schema: {problems}") from exc
    if meta.format != CHECKPOINT_FORMAT:
        raise BadMetadata(f"checkpoint format {meta.format}; this code reads {CHECKPOINT_FORMAT}")
    if meta.algo not in KNOWN_ALGOS:
        raise UnknownArchitecture(
            f"unknown architecture {meta.algo!r}: this code flies {', '.join(KNOWN_ALGOS)}"
        )
    dt = meta.scenario.dt_s
    if dt is not None and not math.isclose(dt, period_s, rel_tol=1e-6):
        raise IncompatiblePolicy(
            f"trained at a {dt} s control period; this engagement ticks every {period_s} s"
        )
    try:
        spec = ObsSpec.from_meta(meta.observation)
    except (TypeError, ValueError) as exc:
        raise IncompatiblePolicy(f"observation layout: {exc}") from exc
    if spec.n_features != meta.architecture.n_features:
        raise IncompatiblePolicy(
            f"observation layout has {spec.n_features} features; "
            f"the network reads {meta.architecture.n_features}"
        )
    if spec.n_evader_slots < scenario.n_evaders:
        raise IncompatiblePolicy(
            f"the policy sees {spec.n_evader_slots} evader(s); "
            f"{scenario.name} flies {scenario.n_evaders}"
        )
    if meta.algo == "maddpg" and meta.teams.pursuers != scenario.n_pursuers:
        raise IncompatiblePolicy(
            f"a MADDPG actor for {meta.teams.pursuers} pursuers cannot fly "
            f"{scenario.name}'s {scenario.n_pursuers}"
        )
    return meta


def _trial(policy: Policy, state: TeamState, scenario: Scenario) -> None:
    bounds = limits_of(scenario.pursuer).bounds
    try:
        with torch.inference_mode():
            act = policy.act(state)
    except Exception as exc:
        raise TrialInferenceFailed(f"trial inference raised {type(exc).__name__}: {exc}") from exc
    want = tuple(state.p_pos.shape)
    if not isinstance(act, torch.Tensor) or tuple(act.shape) != want:
        shape = tuple(act.shape) if isinstance(act, torch.Tensor) else type(act).__name__
        raise TrialInferenceFailed(f"trial inference gave actions of shape {shape}, not {want}")
    if not bool(torch.isfinite(act).all()):
        raise TrialInferenceFailed("trial inference gave NaN or infinite actions")
    low = torch.tensor(bounds.low(), dtype=act.dtype) - _BOUND_TOL
    high = torch.tensor(bounds.high(), dtype=act.dtype) + _BOUND_TOL
    bad = (act < low) | (act > high)
    if bool(bad.any()):
        names = ("a_theta_rad", "a_psi_rad", "a_n")
        comp = sorted({names[int(i)] for i in bad.nonzero()[:, -1].tolist()})
        raise TrialInferenceFailed(
            f"trial inference gave actions outside the pursuers' bounds ({', '.join(comp)})"
        )


def fresh_deployment(scenario: Scenario, seed: int = 0) -> TeamState:
    """A deployment of ``scenario``: the trial observations when nothing is flying."""
    return BatchedWorld(scenario, 1, seed=seed).team_state()


def validate_checkpoint(
    data: bytes,
    scenario: Scenario,
    *,
    period_s: float | None = None,
    state: TeamState | None = None,
    max_bytes: int = MAX_CHECKPOINT_BYTES,
    source: str = "upload",
) -> LearnedPolicy:
    """Every check of the module docstring; a policy ready to fly ``scenario`` or an error.

    Blocking (torch): call it through ``asyncio.to_thread`` from the event loop.
    """
    if len(data) > max_bytes:
        raise UploadTooLarge(len(data), max_bytes)
    raw = _check_header(data)
    _check_meta(raw, scenario, scenario.timing.dt_s if period_s is None else period_s)
    try:
        ckpt = read_checkpoint(data, source=source)
    except CheckpointNonFinite as exc:
        raise NonFiniteWeights(exc.tensor) from exc
    except CheckpointIncompatible as exc:
        raise IncompatiblePolicy(exc.problem) from exc
    except CheckpointError as exc:
        raise NotSafetensors(exc.problem) from exc
    try:
        policy = LearnedPolicy(ckpt, scenario)
    except CheckpointIncompatible as exc:
        raise IncompatiblePolicy(exc.problem) from exc
    _trial(policy, state if state is not None else fresh_deployment(scenario), scenario)
    return policy


# ----------------------------------------------------------------- bookkeeping
class PolicyTarget(Protocol):
    """What flies the policy: the bridge's :class:`~swarmctl.controller.Controller`."""

    def swap_policy(self, policy: Policy) -> None:
        """Fly ``policy`` from the next tick boundary on."""


@dataclass(frozen=True)
class PolicyRecord:
    """One policy as the control plane knows it. ``id`` is the sha256 of the file."""

    id: str
    name: str
    source: Literal["builtin", "upload", "file"]
    meta: dict[str, Any]
    loaded_at_unix_s: float
    policy: Policy = field(repr=False, compare=False)
    #: the checkpoint bytes (rebuild for another scenario); None for a built-in policy
    data: bytes | None = field(default=None, repr=False, compare=False)
    spec: str | None = None

    def public(self) -> dict[str, Any]:
        return {
            "id": self.id,
            "name": self.name,
            "source": self.source,
            "metadata": self.meta,
            "loaded_at_unix_s": self.loaded_at_unix_s,
        }


def builtin_record(spec: str, scenario: Scenario) -> PolicyRecord:
    """A record for a policy named by spec (``heuristic``, ``brnn``, a path)."""
    return record_for(resolve_policy(spec, scenario), spec, scenario)


def record_for(policy: Policy, spec: str, scenario: Scenario) -> PolicyRecord:
    """A record for an already-built ``policy`` that ``spec`` named (the id of its file)."""
    from pathlib import Path

    path = Path(spec)
    if isinstance(policy, LearnedPolicy) and not path.is_file():
        from policy.learned import shipped_checkpoint

        path = shipped_checkpoint(spec, scenario.name) or path
    if isinstance(policy, LearnedPolicy) and path.is_file():
        data = path.read_bytes()
        return PolicyRecord(
            id=hashlib.sha256(data).hexdigest(),
            name=policy.name,
            source="file",
            meta=dict(policy.meta),
            loaded_at_unix_s=time.time(),
            policy=policy,
            data=data,
            spec=spec,
        )
    return PolicyRecord(
        id=f"builtin:{spec}",
        name=policy.name,
        source="builtin",
        meta={"algo": spec},
        loaded_at_unix_s=time.time(),
        policy=policy,
        spec=spec,
    )


@dataclass(frozen=True)
class SwapEntry:
    action: Literal["swap", "rollback"]
    t_unix_s: float
    from_id: str
    to_id: str
    tick: int | None  # the controller's tick count when the swap was requested

    def as_dict(self) -> dict[str, Any]:
        return {
            "action": self.action,
            "t_unix_s": self.t_unix_s,
            "from_id": self.from_id,
            "to_id": self.to_id,
            "tick": self.tick,
        }


class PolicyManager:
    """The active policy, the previous one, the swap history; one swap at a time.

    ``target()`` returns what flies now (the running controller) or ``None`` between
    engagements, when a swap only changes what the next engagement starts with.
    """

    def __init__(
        self,
        initial: PolicyRecord,
        scenario: Callable[[], Scenario],
        *,
        target: Callable[[], PolicyTarget | None] = lambda: None,
        state: Callable[[], TeamState | None] = lambda: None,
        ticks: Callable[[], int | None] = lambda: None,
        on_change: Callable[[SwapEntry, PolicyRecord], None] | None = None,
        max_bytes: int = MAX_CHECKPOINT_BYTES,
        history_len: int = 1000,
    ) -> None:
        self.current = initial
        self.previous: PolicyRecord | None = None
        self.history: deque[SwapEntry] = deque(maxlen=history_len)
        self.rejections: dict[str, int] = {}
        self._scenario, self._target, self._state, self._ticks = scenario, target, state, ticks
        self._on_change = on_change
        self.max_bytes = max_bytes
        self._lock = asyncio.Lock()

    async def upload(self, data: bytes, *, source: str = "upload") -> PolicyRecord:
        """Validate off the loop, then swap; a failure leaves everything as it was."""
        async with self._lock:
            scenario = self._scenario()
            state = self._state()  # built here, on the loop: telemetry is not thread-safe
            try:
                policy = await asyncio.to_thread(
                    validate_checkpoint,
                    data,
                    scenario,
                    state=state,
                    max_bytes=self.max_bytes,
                    source=source,
                )
            except HotSwapError as exc:
                self.rejections[exc.code] = self.rejections.get(exc.code, 0) + 1
                raise
            record = PolicyRecord(
                id=hashlib.sha256(data).hexdigest(),
                name=policy.name,
                source="upload",
                meta=dict(policy.meta),
                loaded_at_unix_s=time.time(),
                policy=policy,
                data=data,
            )
            self._apply("swap", record)
            return record

    async def rollback(self) -> PolicyRecord:
        async with self._lock:
            if self.previous is None:
                raise NothingToRollBack()
            self._apply("rollback", self.previous)
            return self.current

    def _apply(self, action: Literal["swap", "rollback"], record: PolicyRecord) -> None:
        target = self._target()
        if target is not None:
            target.swap_policy(record.policy)  # whole ticks: the controller swaps between them
        entry = SwapEntry(action, time.time(), self.current.id, record.id, self._ticks())
        self.previous, self.current = self.current, record
        self.history.append(entry)
        if self._on_change is not None:
            self._on_change(entry, record)

    async def select(self, spec: str, scenario: Scenario) -> PolicyRecord:
        """Swap to the policy ``spec`` names (``heuristic``, ``brnn``, a path), built
        for ``scenario``; a :class:`~policy.registry.PolicySpecError` leaves all as it was."""
        async with self._lock:
            record = await asyncio.to_thread(builtin_record, spec, scenario)
            if record.id != self.current.id:
                self._apply("swap", record)
            else:
                self.current = record
            return self.current

    async def rebuild_for(self, scenario: Scenario) -> PolicyRecord:
        """The current policy re-made for a new engagement's ``scenario`` (same id)."""
        async with self._lock:
            rec = self.current
            if rec.data is None:
                policy = resolve_policy(rec.spec or "heuristic", scenario)
            else:
                limit = max(self.max_bytes, len(rec.data))  # it was accepted once already
                policy = await asyncio.to_thread(
                    validate_checkpoint, rec.data, scenario, max_bytes=limit
                )
            self.current = PolicyRecord(
                id=rec.id,
                name=rec.name,
                source=rec.source,
                meta=rec.meta,
                loaded_at_unix_s=rec.loaded_at_unix_s,
                policy=policy,
                data=rec.data,
                spec=rec.spec,
            )
            self.previous = None  # the previous one was built for another scenario
            return self.current
