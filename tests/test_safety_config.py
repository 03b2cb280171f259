"""The safety layer's settings from the user's side: ``engage`` flags, serve's
``[safety]`` section and the REST start request reach the layer (a real engagement over
MAVLink against the mock), the values in effect are in ``loop.safety.settings``, and
every bad value is refused naming the key (as the user wrote it) and its bound."""

from __future__ import annotations

import asyncio
import json
from pathlib import Path
from typing import Any

import httpx
import pytest
import torch
from typer.testing import CliRunner

from swarmcore.scenario import load_scenario
from swarmctl.api.host import EngagementHost
from swarmctl.api.plane import ControlPlane, ControlPlaneConfig
from swarmctl.cli import app
from swarmctl.config import ConfigError, load_config
from swarmctl.hotswap import builtin_record

torch.set_num_threads(1)
pytestmark = pytest.mark.timeout(300)
AUTH = {"authorization": "Bearer T"}


async def finished(c: httpx.AsyncClient, timeout_s: float = 180.0) -> dict[str, Any]:
    """``GET /status`` once the engagement has ended (a condition: patient on a loaded
    host)."""
    async with asyncio.timeout(timeout_s):
        while True:
            status = (await c.get("/status")).json()
            if status["engagement"]["state"] == "finished":
                return status
            await asyncio.sleep(0.1)


def _flat(text: str) -> str:
    return " ".join(text.split())  # rich wraps long errors


def _short_fan(tmp_path: Path, max_time_s: float = 12.0) -> Path:
    """3v1-fan cut to ``max_time_s``, its pursuers deployed ~35 m apart (a 10 deg fan at
    400 m, no jitter): inside a 100 m separation from the start, far outside 0.5 m."""
    text = load_scenario("3v1-fan").to_toml()
    text = text.replace("max_time_s = 120.0", f"max_time_s = {max_time_s}")
    text = text.replace("spread_deg = 120.0", "spread_deg = 10.0")
    text = text.replace("position_jitter_m = 40.0", "position_jitter_m = 0.0")
    assert "spread_deg = 10.0" in text and "position_jitter_m = 0.0" in text
    path = tmp_path / "short-fan.toml"
    path.write_text(text.replace('name = "3v1-fan"', 'name = "short-fan"'))
    return path


def _engage(scenario: Path, *flags: str) -> tuple[dict[str, Any], str]:
    argv = ["engage", "-s", str(scenario), "-p", "heuristic", "--speedup", "max", "--json"]
    r = CliRunner().invoke(app, [*argv, *flags])
    assert r.exit_code == 0, r.output
    return json.loads(r.stdout[r.stdout.index("{") :]), r.stderr


def test_the_separation_flag_reaches_the_layer_of_a_real_engagement(tmp_path: Path) -> None:
    sc = _short_fan(tmp_path)
    tiny, _ = _engage(sc, "--separation-m", "0.5")
    wide, _ = _engage(sc, "--separation-m", "100", "--fence-margin-m", "40")
    t, w = tiny["loop"]["safety"], wide["loop"]["safety"]
    assert t["settings"]["min_separation_m"] == 0.5 and t["settings"]["fence_margin_m"] == 20.0
    assert w["settings"]["min_separation_m"] == 100.0 and w["settings"]["fence_margin_m"] == 40.0
    assert t["ticks"] > 50 and w["ticks"] > 50, (t, w)
    assert w["separation_corrections"] > 2 * t["separation_corrections"] + 10, (t, w)


def test_no_safety_flies_uncorrected_and_says_so_loudly(tmp_path: Path) -> None:
    out, err = _engage(_short_fan(tmp_path, 8.0), "--no-safety")
    s = out["loop"]["safety"]
    assert s["settings"]["enabled"] is False and s["ticks"] > 0
    assert s["separation_corrections"] == s["geofence_corrections"] == 0
    assert "WARNING: --no-safety: the safety layer is OFF" in _flat(err)


@pytest.mark.parametrize(
    ("flags", "words"),
    [
        (["--fence-margin-m", "400"], "--fence-margin-m: must be at most half the arena radius "
         "(650 m) = 325 m in 3v1-fan, got 400"),
        (["--separation-m", "-1"], "--separation-m: must be a finite number >= 0, got -1.0"),
        (["--separation-m", "nan"], "--separation-m: must be a finite number >= 0"),
        (["--separation-m", "326"], "--separation-m: must be at most half the arena radius"),
        (["--vertical-margin-m", "71"], "--vertical-margin-m: must be at most a quarter of the "
         "arena's height band (20..300 m) = 70 m"),
        (["--no-safety", "--separation-m", "5"], "--no-safety turns the safety layer off"),
    ],
)
def test_bad_safety_flags_are_refused_naming_the_flag_and_bound(
    flags: list[str], words: str
) -> None:
    r = CliRunner().invoke(app, ["engage", "--scenario", "3v1-fan", *flags])
    assert r.exit_code == 2 and words in _flat(r.output), r.output


@pytest.mark.parametrize(
    ("text", "words"),
    [
        ("[safety]\nfence_margin_m = -1\n", "safety.fence_margin_m: must be a finite number >= 0"),
        ("[safety]\nreaction_s = 50\n", "safety.reaction_s: must be at most 5 s, got 50"),
        ("[safety]\nhorizon_s = inf\n", "safety.horizon_s: must be a finite number >= 0"),
        ("[safety]\nmin_separation = 5\n", "safety.min_separation: unknown key"),
        ('[safety]\nenabled = "sometimes"\n', "safety.enabled"),
    ],
)
def test_bad_safety_config_keys_are_named(tmp_path: Path, text: str, words: str) -> None:
    path = tmp_path / "swarmctl.toml"
    path.write_text(text)
    with pytest.raises(ConfigError) as info:
        load_config(path)
    assert words in str(info.value), str(info.value)


def test_serve_refuses_a_fence_wider_than_its_scenario_allows(tmp_path: Path) -> None:
    path = tmp_path / "swarmctl.toml"
    path.write_text('[engagement]\nscenario = "3v1-fan"\n[safety]\nfence_margin_m = 400\n')
    r = CliRunner().invoke(app, ["serve", "--config", str(path), "--api", "127.0.0.1:0"])
    assert r.exit_code == 2, r.output
    assert "safety.fence_margin_m: must be at most half the arena radius (650 m)" in _flat(
        r.output
    )


def test_the_example_config_documents_every_safety_and_fault_key() -> None:
    from swarmcore.faults import FaultConfig
    from swarmctl.config import SafetySettings

    text = (Path(__file__).resolve().parents[1] / "deploy" / "swarmctl.toml").read_text()
    safety = text[text.index("[safety]") : text.index("[faults]")]
    faults = text[text.index("[faults]") :]
    for key in SafetySettings.model_fields:
        assert f"{key} =" in safety, key
    for key in FaultConfig.model_fields:
        assert f"{key} =" in faults, key


async def test_rest_start_overlays_serve_safety_and_refuses_bad_values(
    tmp_path: Path,
) -> None:
    """serve's [safety] with the request's keys over it reaches the controller; a value
    the scenario cannot take is a 400 naming it, a negative one a 422; nothing flies."""
    from rich.console import Console

    from swarmctl.commands.serve import build_launcher

    cfg_path = tmp_path / "swarmctl.toml"
    cfg_path.write_text(
        f'[engagement]\nscenario = "{_short_fan(tmp_path, 6.0)}"\nspeedup = "max"\n'
        "[safety]\nmin_separation_m = 12.0\nhorizon_s = 3.0\n"
    )
    settings = load_config(cfg_path)
    sc = load_scenario(settings.engagement.scenario)
    launcher = build_launcher(settings, sc, Console(stderr=True))
    host = EngagementHost(sc, launcher=launcher)
    cfg = ControlPlaneConfig(api_port=0, token="T")
    async with (
        ControlPlane(host, builtin_record("heuristic", sc), cfg) as plane,
        httpx.AsyncClient(base_url=plane.url, timeout=30) as c,
    ):
        r = await c.post(
            "/engagements", json={"safety": {"fence_margin_m": 400}}, headers=AUTH
        )
        assert r.status_code == 400, r.text
        assert r.json()["error"] == "bad_settings"
        assert "safety.fence_margin_m: must be at most half the arena radius" in (
            r.json()["reason"]
        )
        r = await c.post("/engagements", json={"safety": {"reaction_s": -1}}, headers=AUTH)
        assert r.status_code == 422, r.text
        assert host.state == "idle" and not host.flying
        r = await c.post(
            "/engagements", json={"safety": {"fence_margin_m": 30.0}}, headers=AUTH
        )
        assert r.status_code == 202, r.text
        status = await finished(c)
        settings_seen = status["loop"]["safety"]["settings"]
    assert host.result is not None and host.result.outcome != "aborted", host.result.reason
    # the request's key, serve's keys, the defaults: all three reached the layer
    assert settings_seen["fence_margin_m"] == 30.0
    assert settings_seen["min_separation_m"] == 12.0 and settings_seen["horizon_s"] == 3.0
    assert settings_seen["vertical_margin_m"] == 2.0 and settings_seen["enabled"] is True
    assert host.result.loop["safety"]["settings"] == settings_seen
