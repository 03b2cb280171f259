"""``swarmctl.toml``: file, environment overrides, options, and every bad key named."""

from __future__ import annotations

from pathlib import Path

import pytest

from swarmctl.config import ConfigError, load_config


def _write(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "swarmctl.toml"
    p.write_text(text)
    return p


def test_defaults_without_a_file(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("SWARMCTL_TOKEN", raising=False)
    s = load_config(None)
    assert (s.api.host, s.api.port, s.token, s.mqtt.url) == ("127.0.0.1", 8080, None, None)
    assert s.engagement.scenario == "5v2" and s.vehicles.connect == []


def test_the_example_config_loads(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("SWARMCTL_TOKEN", raising=False)
    example = Path(__file__).resolve().parents[1] / "deploy" / "swarmctl.toml"
    s = load_config(example)
    assert s.mqtt.fleet and s.api.port > 0


def test_env_overrides_file_and_options_override_env(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    path = _write(
        tmp_path,
        '[api]\nport = 8081\n[mqtt]\nurl = "mqtt://127.0.0.1:1883"\nfleet = "alpha"\n'
        '[engagement]\nscenario = "3v1-fan"\n',
    )
    monkeypatch.setenv("SWARMCTL_API__PORT", "9000")
    monkeypatch.setenv("SWARMCTL_MQTT__FLEET", "bravo")
    monkeypatch.setenv("SWARMCTL_TOKEN", "from-env")
    s = load_config(path)
    assert s.api.port == 9000 and s.mqtt.fleet == "bravo" and s.token == "from-env"
    assert s.mqtt.url == "mqtt://127.0.0.1:1883" and s.engagement.scenario == "3v1-fan"
    s = load_config(path, **{"api.port": 9100, "api.token": "from-cli", "mqtt.url": None})
    assert s.api.port == 9100 and s.token == "from-cli" and s.mqtt.url == "mqtt://127.0.0.1:1883"


@pytest.mark.parametrize(
    ("text", "words"),
    [
        ("[api]\nprot = 1\n", "api.prot: unknown key"),
        ("[apii]\nport = 1\n", "apii: unknown key"),
        ("[api]\nport = 70000\n", "api.port"),
        ('[mqtt]\nurl = "http://broker"\n', "scheme must be mqtt"),
        ('[mqtt]\nfleet = "a/b"\n', "mqtt.fleet"),
        ("[engagement]\nspeedup = 0\n", "engagement.speedup"),
        ("not toml = = =\n", "not valid TOML"),
    ],
)
def test_bad_config_names_the_problem(tmp_path: Path, text: str, words: str) -> None:
    with pytest.raises(ConfigError) as info:
        load_config(_write(tmp_path, text))
    assert words in str(info.value)


def test_missing_file(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="cannot read"):
        load_config(tmp_path / "nope.toml")


def test_an_error_keeps_a_long_path_on_one_line(tmp_path: Path) -> None:
    """rich hard-wraps at the console's width (80 columns off a terminal): an error that
    quotes a long path must not come out cut in two for whoever copies it."""
    from typer.testing import CliRunner

    from swarmctl.cli import app

    deep = tmp_path / ("d" * 70)
    deep.mkdir()
    bad = deep / "broken.toml"
    bad.write_text("[api]\nport = \n")
    r = CliRunner().invoke(app, ["serve", "--config", str(bad)])
    assert r.exit_code != 0
    assert str(bad) in r.output, r.output
