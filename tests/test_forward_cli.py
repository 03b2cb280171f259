"""``--forward`` as users give it: ``swarmctl engage --forward`` and ``serve``'s
``[vehicles] forward``; bad values refused before anything flies (in this process, the
command's own typer app: no interpreter start per refusal), a forwarded engagement in a
subprocess."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink2
from typer.testing import CliRunner

from swarmcore import load_scenario
from swarmctl.cli import app

SWARMCTL = str(Path(sys.executable).with_name("swarmctl"))


def _env() -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("SWARMCTL_")}
    return env | {"COLUMNS": "200"}


@pytest.mark.parametrize(
    ("value", "words"),
    [
        ("udpin:127.0.0.1:14550", "udpin: is not a forward target"),
        ("udp:127.0.0.1", "expected udp:HOST:PORT"),
        ("udp:127.0.0.1:0", "port 0 is out of range 1..65535"),
    ],
)
def test_engage_refuses_a_bad_forward_naming_it(value: str, words: str) -> None:
    code, out = _refused("engage", "--scenario", "3v1-fan", "--forward", value)
    assert code == 2, out
    assert "--forward" in out and words in out and value in out, out


def test_engage_refuses_the_same_target_twice() -> None:
    code, out = _refused(
        "engage", "--forward", "udp:127.0.0.1:14551", "--forward", "udp:127.0.0.1:14551"
    )
    assert code == 2 and "given twice" in out, out


def test_serve_refuses_a_bad_forward_key(tmp_path: Path) -> None:
    cfg = tmp_path / "swarmctl.toml"
    cfg.write_text('[vehicles]\nforward = ["tcp:127.0.0.1:5760"]\n')
    code, out = _refused("serve", "--config", str(cfg))
    assert code == 2 and "vehicles.forward" in out and "tcp:" in out, out


def _refused(*argv: str) -> tuple[int, str]:
    """The exit code and the output (rich's wrapping undone) of the command."""
    r = CliRunner().invoke(app, list(argv), env={"COLUMNS": "200"})
    return r.exit_code, " ".join(r.output.split())


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_engage_forwards_every_vehicle_to_the_other_gcs(tmp_path: Path) -> None:
    # 20 simulated seconds are enough to see every vehicle forwarded; any end will do.
    sc = load_scenario("3v1-fan")
    sc = sc.model_copy(update={"timing": sc.timing.model_copy(update={"max_time_s": 20.0})})
    scenario = tmp_path / "short-3v1.toml"
    scenario.write_text(sc.to_toml())
    gcs = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)  # where QGroundControl listens
    gcs.bind(("127.0.0.1", 0))
    gcs.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
    port = gcs.getsockname()[1]
    try:
        r = subprocess.run(
            [SWARMCTL, "engage", "--scenario", str(scenario), "--policy", "heuristic",
             "--speedup", "max", "--seed", "1", "--forward", f"udp:127.0.0.1:{port}", "--json"],
            capture_output=True, text=True, timeout=240, env=_env(),
        )
        gcs.setblocking(False)
        parser = mavlink2.MAVLink(None)
        seen: set[tuple[int, str]] = set()
        while True:
            try:
                data = gcs.recv(65536)
            except BlockingIOError:
                break
            for m in parser.parse_buffer(data) or ():
                seen.add((m.get_srcSystem(), m.get_type()))
    finally:
        gcs.close()
    result = json.loads(r.stdout)
    assert result["outcome"] in ("captured", "escaped", "timeout"), result["reason"]
    for sysid in (1, 2, 3, 101):
        assert (sysid, "HEARTBEAT") in seen and (sysid, "GLOBAL_POSITION_INT") in seen, sysid
