"""Hot-swap validation: every kind of bad upload gets its own error (and HTTP status);
good uploads fly; the manager swaps, keeps the previous policy, rolls back, logs."""

from __future__ import annotations

import io
import math
from collections.abc import Callable

import pytest
import torch
from policy_bytes import checkpoint_bytes, raw_safetensors
from safetensors.torch import save as st_save

from policy.base import Policy
from swarmcore import load_scenario
from swarmctl.hotswap import (
    BadMetadata,
    HotSwapError,
    IncompatiblePolicy,
    NonFiniteWeights,
    NothingToRollBack,
    NotSafetensors,
    PolicyManager,
    SwapEntry,
    TrialInferenceFailed,
    UnknownArchitecture,
    UploadTooLarge,
    builtin_record,
    fresh_deployment,
    validate_checkpoint,
)

torch.set_num_threads(1)
SC = load_scenario("5v2")


def _set(path: str, value: object) -> Callable[[dict], None]:
    def edit(meta: dict) -> None:
        *parents, last = path.split(".")
        node = meta
        for p in parents:
            node = node[p]
        node[last] = value

    return edit


def _drop(key: str) -> Callable[[dict], None]:
    return lambda meta: meta.pop(key)


def _nan(tensors: dict[str, torch.Tensor]) -> None:
    name = sorted(tensors)[0]
    tensors[name].view(-1)[0] = math.nan


def _huge(tensors: dict[str, torch.Tensor]) -> None:
    # Finite weights whose products overflow: only the trial inference can tell.
    for t in tensors.values():
        t.fill_(3e38)
        t[..., ::2] *= -1


def _torch_pickle() -> bytes:
    buf = io.BytesIO()
    torch.save({"w": torch.zeros(3)}, buf)
    return buf.getvalue()


GOOD = checkpoint_bytes(SC)

BAD: dict[str, tuple[Callable[[], bytes], type[HotSwapError], int, str]] = {
    "empty": (lambda: b"", NotSafetensors, 400, "too short"),
    "garbage": (lambda: b"\x00\x01 not a checkpoint at all" * 10, NotSafetensors, 400, "header"),
    "pickle": (_torch_pickle, NotSafetensors, 400, "not safetensors"),
    "truncated": (lambda: GOOD[: len(GOOD) - 100], NotSafetensors, 400, "unreadable"),
    "no-metadata": (
        lambda: st_save({"w": torch.zeros(2)}), BadMetadata, 422, "no swarmctl metadata"
    ),
    "metadata-not-json": (
        lambda: raw_safetensors({"w": torch.zeros(2)}, "{not json"), BadMetadata, 422, "not JSON"
    ),
    "metadata-missing-key": (
        lambda: checkpoint_bytes(SC, meta_edit=_drop("teams")), BadMetadata, 422, "teams"
    ),
    "metadata-wrong-type": (
        lambda: checkpoint_bytes(SC, meta_edit=_set("architecture.hidden", "big")),
        BadMetadata, 422, "architecture.hidden",
    ),
    "format-version": (
        lambda: checkpoint_bytes(SC, meta_edit=_set("format", 99)), BadMetadata, 422, "format 99"
    ),
    "unknown-architecture": (
        lambda: checkpoint_bytes(SC, meta_edit=_set("algo", "transformer")),
        UnknownArchitecture, 422, "transformer",
    ),
    "control-period": (
        lambda: checkpoint_bytes(SC, meta_edit=_set("scenario.dt_s", 0.05)),
        IncompatiblePolicy, 409, "control period",
    ),
    "observation-layout": (
        lambda: checkpoint_bytes(SC, meta_edit=_set("observation.feature_names", ["x"])),
        IncompatiblePolicy, 409, "observation layout",
    ),
    "too-few-evader-slots": (
        lambda: checkpoint_bytes(load_scenario("3v1-fan")), IncompatiblePolicy, 409, "evader"
    ),
    "maddpg-team-size": (
        lambda: checkpoint_bytes(SC, algo="maddpg", meta_edit=_set("teams.pursuers", 3)),
        IncompatiblePolicy, 409, "MADDPG",
    ),
    "action-limits": (
        lambda: checkpoint_bytes(SC, meta_edit=_set("action.n_max", 9.0)),
        IncompatiblePolicy, 409, "n_max",
    ),
    "weights-do-not-fit": (
        lambda: checkpoint_bytes(SC, meta_edit=_set("architecture.hidden", 16)),
        IncompatiblePolicy, 409, "do not fit",
    ),
    "nan-weight": (lambda: checkpoint_bytes(SC, tensor_edit=_nan), NonFiniteWeights, 422, "NaN"),
    "overflowing-weights": (
        lambda: checkpoint_bytes(SC, tensor_edit=_huge), TrialInferenceFailed, 422, "NaN or inf"
    ),
}


def test_good_checkpoint_flies() -> None:
    policy = validate_checkpoint(GOOD, SC)
    act = policy.act(fresh_deployment(SC))
    assert act.shape == (1, SC.n_pursuers, 3) and bool(torch.isfinite(act).all())


def test_maddpg_of_the_right_size_flies() -> None:
    validate_checkpoint(checkpoint_bytes(SC, algo="maddpg"), SC)


def test_too_large() -> None:
    with pytest.raises(UploadTooLarge) as info:
        validate_checkpoint(GOOD, SC, max_bytes=1000)
    assert info.value.status_code == 413 and info.value.size_bytes == len(GOOD)


@pytest.mark.parametrize("case", sorted(BAD))
def test_each_bad_upload_has_its_reason(case: str) -> None:
    make, cls, status, words = BAD[case]
    with pytest.raises(HotSwapError) as info:
        validate_checkpoint(make(), SC)
    assert type(info.value) is cls, info.value
    assert info.value.status_code == status
    assert words.lower() in info.value.reason.lower(), info.value.reason


class _Flies:
    """Records what it was told to fly: the one method a PolicyTarget has."""

    def __init__(self) -> None:
        self.flown: list[Policy] = []

    def swap_policy(self, policy: Policy) -> None:
        self.flown.append(policy)


async def test_manager_swaps_keeps_previous_and_rolls_back() -> None:
    target = _Flies()
    changes: list[tuple[SwapEntry, str]] = []
    initial = builtin_record("heuristic", SC)
    mgr = PolicyManager(
        initial, lambda: SC, target=lambda: target,
        on_change=lambda e, r: changes.append((e, r.id)),
    )
    with pytest.raises(NothingToRollBack):
        await mgr.rollback()
    rec = await mgr.upload(GOOD)
    assert mgr.current is rec and mgr.previous is initial
    assert len(rec.id) == 64 and target.flown == [rec.policy]
    with pytest.raises(NonFiniteWeights):
        await mgr.upload(checkpoint_bytes(SC, tensor_edit=_nan))
    assert mgr.current is rec and target.flown == [rec.policy]  # untouched by a failure
    assert mgr.rejections == {"non_finite_weights": 1}
    back = await mgr.rollback()
    assert back is initial and target.flown[-1] is initial.policy and mgr.previous is rec
    assert [(e.action, e.from_id, e.to_id) for e in mgr.history] == [
        ("swap", "builtin:heuristic", rec.id),
        ("rollback", rec.id, "builtin:heuristic"),
    ]
    assert [c[1] for c in changes] == [rec.id, "builtin:heuristic"]


async def test_manager_validates_against_the_running_state() -> None:
    # A state where every pursuer is inactive and evaders captured still must give
    # in-bound actions; the manager hands the current state to the trial.
    state = fresh_deployment(SC, seed=3)
    mgr = PolicyManager(builtin_record("heuristic", SC), lambda: SC, state=lambda: state)
    rec = await mgr.upload(checkpoint_bytes(SC, seed=1))
    assert mgr.current is rec


def test_every_shipped_checkpoint_passes_the_upload_checks() -> None:
    from pathlib import Path

    import policy

    shipped = sorted((Path(policy.__file__).parent / "checkpoints").glob("*.safetensors"))
    assert len(shipped) >= 6
    for path in shipped:
        algo, scenario = path.stem.split("-", 1)
        sc = load_scenario(scenario)
        if algo == "evader":  # the learned evaders ship beside them: refused, by name
            with pytest.raises(UnknownArchitecture, match="is an evader network"):
                validate_checkpoint(path.read_bytes(), sc, source=path.name)
            continue
        validate_checkpoint(path.read_bytes(), sc, source=path.name)
        rec = builtin_record(algo, sc)
        assert rec.source == "file" and len(rec.id) == 64


class _Overload:
    """A policy commanding twice the load factor the pursuers can pull."""

    name = "overload"

    def act(self, state: object) -> torch.Tensor:
        n_max = SC.pursuer.n_max
        return torch.tensor([[[0.5, 0.0, 2 * n_max]] * SC.n_pursuers])


class _WrongShape:
    name = "wrong-shape"

    def act(self, state: object) -> torch.Tensor:
        return torch.zeros(1, SC.n_pursuers, 2)


@pytest.mark.parametrize(("policy", "words"), [(_Overload(), "a_n"), (_WrongShape(), "shape")])
def test_trial_inference_catches_what_the_head_would_not(policy: Policy, words: str) -> None:
    from swarmctl.hotswap import _trial

    with pytest.raises(TrialInferenceFailed, match=words):
        _trial(policy, fresh_deployment(SC), SC)
