"""``swarmctl sitl``: a real process on loopback, stopped by Ctrl-C (SIGINT)."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time

import pytest
from sitl_helpers import free_udp_port
from typer.testing import CliRunner

from sitl_mock.mavlink.dialect import mavlink
from swarmctl.cli import app
from swarmctl.commands.sitl import parse_udp_target


def test_sitl_process_streams_and_stops_cleanly_on_ctrl_c() -> None:
    gcs_port, api_base = free_udp_port(), free_udp_port()
    with (
        socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as gcs,
        socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as api,
    ):
        gcs.bind(("127.0.0.1", gcs_port))
        api.bind(("127.0.0.1", api_base))  # pursuer 1's own link sends here
        gcs.settimeout(30.0)
        api.settimeout(30.0)
        proc = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "swarmctl.cli",
                "sitl",
                "--scenario",
                "3v1-fan",
                "--gcs",
                f"udp://127.0.0.1:{gcs_port}",
                "--api-base-port",
                str(api_base),
                "--speedup",
                "5",
                "--seed",
                "4",
                "--rate",
                "sys_status=2",
            ],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env={**os.environ, "PYTHONUNBUFFERED": "1"},
        )
        try:
            parser = mavlink.MAVLink(None)
            seen: set[int] = set()
            deadline = time.monotonic() + 30.0
            while seen != {1, 2, 3, 101} and time.monotonic() < deadline:
                data, _ = gcs.recvfrom(4096)
                for m in parser.parse_buffer(data) or []:
                    if m.get_type() == "HEARTBEAT":
                        seen.add(m.get_srcSystem())
            assert seen == {1, 2, 3, 101}
            data, _ = api.recvfrom(4096)
            assert {m.get_srcSystem() for m in mavlink.MAVLink(None).parse_buffer(data) or []} == {
                1
            }
            time.sleep(1.2)  # at least one status line
            proc.send_signal(signal.SIGINT)
            out, err = proc.communicate(timeout=20)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    assert proc.returncode == 0, err
    assert "shared link: 127.0.0.1:" in out
    assert "pursuer 1: 127.0.0.1:" in out and f"-> 127.0.0.1:{api_base}" in out
    assert "AUTO.LOITER" in out  # the status line
    assert "mock SITL stopped" in out
    assert "Traceback" not in err


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--gcs", "udp://nohost"], "--gcs"),
        (["--gcs", "udp://127.0.0.1:99999"], "outside 1..65535"),
        (["--speedup", "0"], "--speedup"),
        (["--autopilot", "inav"], "--autopilot"),
        (["--scenario", "no-such-scenario"], "no built-in scenario"),
        (["--api-base-port", "65534"], "api_base_port"),
        (["--rate", "ATTITUDE"], "NAME=HZ"),
        (["--rate", "NOPE=5"], "not a MAVLink"),
        (["--rate", "ATTITUDE=500"], "between 0 and 100 Hz"),
    ],
)
def test_sitl_refuses_bad_options_with_a_clear_error(args: list[str], message: str) -> None:
    result = CliRunner().invoke(app, ["sitl", *args])
    assert result.exit_code == 2
    assert message in result.output


def test_udp_target_forms() -> None:
    assert parse_udp_target("udp://127.0.0.1:14550") == ("127.0.0.1", 14550)
    assert parse_udp_target("udpout:10.0.0.2:14551") == ("10.0.0.2", 14551)
    assert parse_udp_target("localhost:1") == ("localhost", 1)
    with pytest.raises(ValueError, match="not a number"):
        parse_udp_target("udp://h:x")
