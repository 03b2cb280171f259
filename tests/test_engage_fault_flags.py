"""``swarmctl engage`` with ``--signing-key`` and the fault flags: refusals name the
option (in-process), and one signed engagement with a dead link flies end to end."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from typer.testing import CliRunner

from swarmcore.scenario import load_scenario
from swarmctl.cli import app

KEY_HEX = bytes(range(1, 33)).hex()


@pytest.mark.parametrize(
    ("argv", "words"),
    [
        (["--loss", "5", "--connect", "udpin:127.0.0.1:14550"],
         "cannot be used with vehicles.connect (real vehicles, --connect)"),
        (["--loss", "150"], "--loss"),
        (["--latency-ms", "-3"], "--latency-ms"),
        (["--kill-vehicle", "2@soon"], "SYSID@SECONDS"),
        (["--kill-vehicle", "2@9-3"], "end_s"),
        (["--signing-key", "/nonexistent/fleet.key"], "--signing-key"),
    ],
)
def test_bad_fault_and_signing_options_are_named(argv: list[str], words: str) -> None:
    r = CliRunner().invoke(app, ["engage", "--scenario", "3v1-fan", *argv])
    assert r.exit_code == 2 and words in " ".join(r.output.split()), r.output  # rich wraps


def test_a_short_key_file_is_refused(tmp_path: Path) -> None:
    key = tmp_path / "short.key"
    key.write_bytes(b"0123")
    r = CliRunner().invoke(app, ["engage", "--signing-key", str(key)])
    assert r.exit_code == 2 and "32 raw bytes" in r.output, r.output


def test_signed_engagement_with_a_dead_link_end_to_end(tmp_path: Path) -> None:
    key = tmp_path / "fleet.key"
    key.write_text(KEY_HEX + "\n")
    sc = load_scenario("3v1-triangle")
    text = sc.to_toml().replace("radius_m = 25.0", "radius_m = 0.01")
    text = text.replace("max_time_s = 120.0", "max_time_s = 30.0").replace(
        'name = "3v1-triangle"', 'name = "no-capture"'
    )
    path = tmp_path / "no-capture.toml"
    path.write_text(text)
    r = CliRunner().invoke(
        app,
        [
            "engage",
            "--scenario",
            str(path),
            "--policy",
            "heuristic",
            "--json",
            "--speedup",
            "max",
            "--signing-key",
            str(key),
            "--kill-vehicle",
            # in the mock's time: after the start-up (streams, boot wait, switch-in: about
            # 1 s here, up to 14 s when a HOME_POSITION is lost), and early enough that the
            # vehicle rejoins (about 2 s after its link is back) before the 30 s are up
            "3@16-22",
            "--loss",
            "5",
        ],
    )
    assert r.exit_code == 0, r.output
    out = json.loads(r.output[r.output.index("{") :])
    assert out["outcome"] == "timeout", out["reason"]
    kinds = [e["kind"] for e in out["events"] if e["sysid"] == 3]
    assert "stale" in kinds and "rejoined" in kinds, kinds
    link = next(iter(out["links"].values()))
    assert link["received"] > 100 and link["bad_signature"] == link["unsigned"] == 0
