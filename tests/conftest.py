"""Shared fixtures: the mock fleet with a pymavlink GCS, and torch on one thread.

``fleet`` starts a :class:`~sitl_mock.mavlink.MockSitl` sending to a real ``mavutil``
GCS on a free loopback port and waits for pursuer 1's first heartbeat (a condition, not
a sleep). A module or a test says which fleet with the ``fleet`` marker, whose keywords
go to :func:`open_fleet` (``scenario``, ``seed``, ``speedup``, ``autopilot``,
``wait_heartbeat``, and any other ``MockSitl`` keyword), e.g.
``pytestmark = pytest.mark.fleet(scenario="5v2", seed=3)``.

Whole engagements fly on the lockstep clock (``fly_embedded(..., speedup=LOCKSTEP)``):
simulated time only moves when both sides have done their work, so they do not depend
on the host's speed. A test that talks to a flying engagement in real time (REST, MQTT)
paces the lockstep clock with ``paced_lockstep(x)``: at most ``x`` simulated seconds per
wall second, so the engagement cannot end before the test has spoken, and still never
stale on a slow host. The mock-only tests talk to the mock from a real-time pymavlink
client, so they stay on a scaled clock and wait on conditions.
"""

from __future__ import annotations

import contextlib
import importlib.util
import sys
from collections.abc import AsyncIterator, Callable
from pathlib import Path
from types import ModuleType
from typing import Any

import pytest
import torch
from sitl_helpers import Gcs

import swarmctl.embedded
from sitl_mock.mavlink import MockSitl
from swarmcore import load_scenario
from swarmcore.clock import VirtualClock

torch.set_num_threads(1)

#: ``fly_embedded``'s speedup for the lockstep virtual clock
LOCKSTEP = "max"
#: the mock-only tests' scaled clock (their GCS runs in real time)
FLEET_SPEEDUP = 5.0


def load_script(name: str) -> ModuleType:
    """``scripts/<name>.py`` imported as a module (the scripts are not a package)."""
    path = Path(__file__).resolve().parent.parent / "scripts" / f"{name}.py"
    spec = importlib.util.spec_from_file_location(name, path)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod  # as an import would: a dataclass of the script needs it
    spec.loader.exec_module(mod)
    return mod


def spec_of_engage(args: list[str]) -> Any:
    """The :class:`~swarmctl.spec.EngagementSpec` that ``swarmctl engage ARGS`` builds,
    stopped before anything flies."""
    from typer.testing import CliRunner

    from swarmctl.cli import app
    from swarmctl.spec import EngagementSpec

    built: list[EngagementSpec] = []
    real_build = EngagementSpec.build.__func__  # type: ignore[attr-defined]

    def spy(cls: type[EngagementSpec], data: dict, **kw: object) -> EngagementSpec:
        built.append(real_build(cls, data, **kw))
        raise SystemExit(0)  # stop before anything flies

    mp = pytest.MonkeyPatch()
    mp.setattr(EngagementSpec, "build", classmethod(spy))
    try:
        res = CliRunner().invoke(app, ["engage", *args])
    finally:
        mp.undo()
    assert built, res.output
    return built[0]


@contextlib.asynccontextmanager
async def open_fleet(
    scenario: str = "3v1-fan",
    *,
    seed: int = 0,
    speedup: float = FLEET_SPEEDUP,
    wait_heartbeat: bool = True,
    **sitl_kw: Any,
) -> AsyncIterator[tuple[MockSitl, Gcs]]:
    """A mock fleet of ``scenario`` sending to a fresh GCS: ``(sitl, gcs)``."""
    gcs = Gcs()
    try:
        async with MockSitl(
            load_scenario(scenario),
            seed=seed,
            speedup=speedup,
            gcs=("127.0.0.1", gcs.port),
            **sitl_kw,
        ) as sitl:
            if wait_heartbeat:
                await gcs.wait_heartbeat(1)
            yield sitl, gcs
    finally:
        gcs.close()


@pytest.fixture
async def fleet(request: pytest.FixtureRequest) -> AsyncIterator[tuple[MockSitl, Gcs]]:
    marker = request.node.get_closest_marker("fleet")
    kwargs = dict(marker.kwargs) if marker is not None else {}
    async with open_fleet(**kwargs) as pair:
        yield pair


@pytest.fixture
def paced_lockstep(monkeypatch: pytest.MonkeyPatch) -> Callable[[float], None]:
    """``paced_lockstep(x)``: this test's lockstep engagements (``speedup="max"``, also
    through serve's launchers) run at most ``x`` times real time."""

    def pace(max_speedup: float) -> None:
        class Paced(VirtualClock):
            def __init__(self, **kw: Any) -> None:
                super().__init__(max_speedup=max_speedup, **kw)

        monkeypatch.setattr(swarmctl.embedded, "VirtualClock", Paced)

    return pace
