"""The mock's faults in engagements started by ``swarmctl serve``: its ``[faults]``
section and the REST start request's ``faults`` (over it) reach the embedded mock (its
counters show what it lost, delayed, refused), validated as ``engage``'s flags are
(swarmctl.spec), and refused against real vehicles."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import httpx
import pytest
import torch
from rich.console import Console
from test_safety_config import _flat, _short_fan, finished
from typer.testing import CliRunner

from swarmcore.scenario import load_scenario
from swarmctl.api.host import EngagementHost
from swarmctl.api.launchers import EmbeddedLauncher, links_launcher
from swarmctl.api.plane import ControlPlane, ControlPlaneConfig
from swarmctl.cli import app
from swarmctl.commands.serve import build_launcher
from swarmctl.config import ConfigError, load_config
from swarmctl.hotswap import builtin_record

torch.set_num_threads(1)
pytestmark = pytest.mark.timeout(300)
AUTH = {"authorization": "Bearer T"}


def _settings(tmp_path: Path, extra: str) -> Any:
    path = tmp_path / "swarmctl.toml"
    scenario = _short_fan(tmp_path, 8.0)
    path.write_text(f'[engagement]\nscenario = "{scenario}"\nspeedup = "max"\n{extra}')
    return load_config(path)


async def test_serve_config_and_request_faults_reach_the_mock(tmp_path: Path) -> None:
    settings = _settings(tmp_path, "[faults]\nloss_pct = 10.0\nseed = 3\n")
    sc = load_scenario(settings.engagement.scenario)
    launcher = build_launcher(settings, sc, Console(stderr=True))
    assert isinstance(launcher, EmbeddedLauncher)
    host = EngagementHost(sc, launcher=launcher)
    cfg = ControlPlaneConfig(api_port=0, token="T")
    async with (
        ControlPlane(host, builtin_record("heuristic", sc), cfg) as plane,
        httpx.AsyncClient(base_url=plane.url, timeout=30) as c,
    ):
        # serve's 10 % loss, and this request's 20 ms latency over it
        r = await c.post("/engagements", json={"faults": {"latency_ms": 20}}, headers=AUTH)
        assert r.status_code == 202, r.text
        await finished(c)
        lossy = launcher.last_mock_counters
        # the request turns the loss off again for its engagement: nothing lost
        r = await c.post("/engagements", json={"faults": {"loss_pct": 0}}, headers=AUTH)
        assert r.status_code == 202, r.text
        await finished(c)
        clean = launcher.last_mock_counters
    assert lossy is not None and lossy["faults"] is not None, lossy
    f = lossy["faults"]
    assert f["lost_rx"] > 0 and f["lost_tx"] > 0, f
    assert f["delayed_rx"] > 0 and f["delayed_tx"] > 0, f
    # 10 % of what went through: roughly one datagram in ten lost each way
    assert 0.03 < f["lost_tx"] / (f["lost_tx"] + f["delayed_tx"]) < 0.2, f
    assert clean is not None and clean["faults"] is None, clean  # no fault left: no injector


async def test_a_request_refusing_modes_reaches_the_mock(tmp_path: Path) -> None:
    settings = _settings(tmp_path, "")
    sc = load_scenario(settings.engagement.scenario)
    launcher = build_launcher(settings, sc, Console(stderr=True))
    host = EngagementHost(sc, launcher=launcher)
    cfg = ControlPlaneConfig(api_port=0, token="T")
    async with (
        ControlPlane(host, builtin_record("heuristic", sc), cfg) as plane,
        httpx.AsyncClient(base_url=plane.url, timeout=30) as c,
    ):
        r = await c.post("/engagements", json={"faults": {"refuse_modes": [2]}}, headers=AUTH)
        assert r.status_code == 202, r.text
        await finished(c)
    counters = launcher.last_mock_counters
    assert counters is not None and counters["fault_refusals"] > 0, counters


async def test_bad_request_faults_are_refused_before_anything_flies(tmp_path: Path) -> None:
    settings = _settings(tmp_path, "[faults]\nloss_pct = 5.0\n")
    sc = load_scenario(settings.engagement.scenario)
    launcher = build_launcher(settings, sc, Console(stderr=True))
    host = EngagementHost(sc, launcher=launcher)
    cfg = ControlPlaneConfig(api_port=0, token="T")
    async with (
        ControlPlane(host, builtin_record("heuristic", sc), cfg) as plane,
        httpx.AsyncClient(base_url=plane.url, timeout=30) as c,
    ):
        for body, words in (
            ({"kill": ["9@3"]}, "faults.kill: no such vehicle in short-fan's embedded mock: "
             "system id(s) [9] (it flies pursuers 1..3, targets 101)"),
            ({"refuse_modes": [101]}, "faults.refuse_modes: no such vehicle"),
        ):
            r = await c.post("/engagements", json={"faults": body}, headers=AUTH)
            assert r.status_code == 400 and r.json()["error"] == "bad_settings", r.text
            assert words in r.json()["reason"], r.text
        for body in ({"loss_pct": 150}, {"kill": ["2@soon"]}, {"gps_glitch": ["3@1"]}):
            r = await c.post("/engagements", json={"faults": body}, headers=AUTH)
            assert r.status_code == 422, r.text
        assert host.state == "idle" and launcher.last_mock_counters is None


async def test_request_faults_are_refused_against_real_vehicles() -> None:
    sc = load_scenario("3v1-fan")
    host = EngagementHost(sc, launcher=links_launcher(["udpin:127.0.0.1:0"], live=False))
    cfg = ControlPlaneConfig(api_port=0, token="T")
    async with (
        ControlPlane(host, builtin_record("heuristic", sc), cfg) as plane,
        httpx.AsyncClient(base_url=plane.url, timeout=30) as c,
    ):
        r = await c.post("/engagements", json={"faults": {"loss_pct": 5}}, headers=AUTH)
        assert r.status_code == 400, r.text
        assert (
            "faults.loss_pct: faults are injected by the embedded mock SITL; they cannot be "
            "used with vehicles.connect"
        ) in r.json()["reason"]
        assert host.state == "idle"


def test_serve_refuses_configured_faults_with_real_vehicles(tmp_path: Path) -> None:
    path = tmp_path / "swarmctl.toml"
    path.write_text(
        '[engagement]\nscenario = "3v1-fan"\n[vehicles]\nconnect = ["udpin:127.0.0.1:0"]\n'
        '[faults]\nkill = ["2@10"]\n'
    )
    r = CliRunner().invoke(app, ["serve", "--config", str(path), "--api", "127.0.0.1:0"])
    assert r.exit_code == 2, r.output
    assert "faults.kill: faults are injected by the embedded mock SITL" in _flat(r.output)


@pytest.mark.parametrize(
    ("text", "words"),
    [
        ("[faults]\nloss_pct = 150\n", "faults.loss_pct: Input should be less than or equal"),
        ('[faults]\nkill = ["2@soon"]\n', "faults.kill: '2@soon' is not SYSID@SECONDS"),
        ('[faults]\ngps_glitch = ["3@1"]\n', "faults.gps_glitch: '3@1' is not SYSID@SECONDS"),
        ("[faults]\ntelemetry_rate_factor = 0\n", "faults.telemetry_rate_factor"),
        ("[faults]\nrefuse_mode = [2]\n", "faults.refuse_mode: unknown key"),
    ],
)
def test_bad_fault_config_keys_are_named(tmp_path: Path, text: str, words: str) -> None:
    path = tmp_path / "swarmctl.toml"
    path.write_text(text)
    with pytest.raises(ConfigError) as info:
        load_config(path)
    assert words in str(info.value), str(info.value)


@pytest.mark.parametrize(
    ("flags", "words"),
    [
        (["--telemetry-rate-factor", "0"], "--telemetry-rate-factor: Input should be greater"),
        (["--gps-glitch", "2@3"], "--gps-glitch: '2@3' is not SYSID@SECONDS[-SECONDS]:METERS"),
        (["--refuse-modes", "101"], "--refuse-modes: no such vehicle in 3v1-fan's embedded"),
        (["--kill-vehicle", "9@1"], "--kill-vehicle: no such vehicle in 3v1-fan's embedded"),
        (["--refuse-modes", "2", "--connect", "udpin:127.0.0.1:14550"],
         "--refuse-modes: faults are injected by the embedded mock SITL"),
    ],
)
def test_engage_flags_of_the_other_faults_are_named(flags: list[str], words: str) -> None:
    r = CliRunner().invoke(app, ["engage", "--scenario", "3v1-fan", *flags])
    assert r.exit_code == 2 and words in _flat(r.output), r.output


def test_engage_refuse_modes_reaches_the_mock(tmp_path: Path) -> None:
    import json

    argv = ["engage", "-s", str(_short_fan(tmp_path, 6.0)), "-p", "heuristic", "--json"]
    r = CliRunner().invoke(app, [*argv, "--speedup", "max", "--refuse-modes", "2"])
    assert r.exit_code == 0, r.output
    out = json.loads(r.stdout[r.stdout.index("{") :])
    refused = [e for e in out["events"] if e["kind"] == "mode-failed"]
    assert [e["sysid"] for e in refused] == [2], out["events"]
    assert "TEMPORARILY_REJECTED" in refused[0]["text"]
    assert out["outcome"] != "aborted", out["reason"]  # the other two fly on
