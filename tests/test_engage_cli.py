"""``swarmctl engage`` as a user runs it: a real process, real sockets, real files."""

from __future__ import annotations

import asyncio
import json
import os
import signal
import socket
import sys
from pathlib import Path

from pymavlink import mavutil

from sitl_mock.mavlink import MockSitl
from swarmcore.clock import ScaledClock
from swarmcore.scenario import load_scenario

ROOT = Path(__file__).resolve().parents[1]


def _short_scenario(tmp: Path) -> Path:
    """3v1-fan with a wide capture radius: a capture within seconds."""
    text = load_scenario("3v1-fan").to_toml().replace("radius_m = 25.0", "radius_m = 150.0")
    # Its own name: no checkpoint ships for it, so the default policy is the rule-based one.
    text = text.replace('name = "3v1-fan"', 'name = "quick"')
    path = tmp / "quick.toml"
    path.write_text(text, encoding="utf-8")
    return path


async def _run(*args: str, timeout_s: float = 120.0) -> tuple[int, str, str]:
    proc = await asyncio.create_subprocess_exec(
        sys.executable,
        "-m",
        "swarmctl.cli",
        *args,
        cwd=ROOT,
        stdout=asyncio.subprocess.PIPE,
        stderr=asyncio.subprocess.PIPE,
        env={**os.environ, "COLUMNS": "250"},  # one error message, one line
    )
    out, err = await asyncio.wait_for(proc.communicate(), timeout_s)
    return proc.returncode or 0, out.decode(), err.decode()


async def test_json_result_and_record(tmp_path: Path) -> None:
    sc = _short_scenario(tmp_path)
    rec = tmp_path / "rec"
    code, out, err = await _run(
        "engage",
        "--scenario",
        str(sc),
        "--speedup",
        "5",
        "--seed",
        "3",
        "--json",
        "--record",
        str(rec),
    )
    assert code == 0, err
    res = json.loads(out)
    assert res["scenario"] == "quick@v1" and res["outcome"] == "captured"
    assert res["policy"] == "heuristic" and "no brnn checkpoint" in err
    assert res["evaders"][0]["id"] == 101 and res["evaders"][0]["captured_at_s"] > 0
    assert res["duration_s"] > 0
    assert set(res["loop"]) >= {
        "rate_hz",
        "ticks",
        "deadline_misses",
        "latency_ms_p50",
        "latency_ms_p99",
    }
    assert json.loads((rec / "result.json").read_text())["outcome"] == "captured"
    assert (rec / "trajectory.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # The tlog reads back with pymavlink, both directions in it.
    log = mavutil.mavlink_connection(str(rec / "engagement.tlog"))
    types: dict[str, int] = {}
    while (m := log.recv_match()) is not None:
        types[m.get_type()] = types.get(m.get_type(), 0) + 1
    assert types.get("SET_ATTITUDE_TARGET", 0) > 10 and types.get("GLOBAL_POSITION_INT", 0) > 10
    assert types.get("COMMAND_LONG", 0) >= 3 and types.get("COMMAND_ACK", 0) >= 3
    assert sorted(res["held"]) == [1, 2, 3]


async def test_bad_arguments_are_refused_clearly() -> None:
    code, _, err = await _run("engage", "--connect", "serial:/dev/ttyS0")
    assert code == 2 and "udpin:HOST:PORT" in err
    code, _, err = await _run("engage", "--connect", "udpin:127.0.0.1:14550", "--speedup", "4")
    assert code == 2 and "--speedup: only applies" in err
    code, _, err = await _run("engage", "--policy", "nonsense")
    assert code == 2 and "unknown policy" in err
    code, _, err = await _run("engage", "--scenario", "3v1-fan", "--pursuers", "1,2")
    assert code == 2 and "embedded mock numbers its own" in err


async def test_connect_without_live_refuses_to_arm_or_switch() -> None:
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    port = sock.getsockname()[1]
    sock.close()  # the CLI binds it next (a loopback port nobody else wants)
    sc = load_scenario("3v1-fan")
    async with MockSitl(sc, seed=0, clock=ScaledClock(1.0), gcs=("127.0.0.1", port)) as sitl:
        code, out, err = await _run(
            "engage",
            "--scenario",
            "3v1-fan",
            "--connect",
            f"udpin:127.0.0.1:{port}",
            "--policy",
            "heuristic",
            "--json",
        )
        res = json.loads(out)
        assert code == 1 and res["outcome"] == "aborted"
        assert "--live" in res["reason"] and "--live" in err
        for sysid in sitl.pursuer_ids:  # nothing was switched
            assert sitl.vehicle(sysid).mode.name == "AUTO.LOITER"


async def test_ctrl_c_holds_every_pursuer() -> None:
    proc = await asyncio.create_subprocess_exec(
        sys.executable,
        "-m",
        "swarmctl.cli",
        "engage",
        "--scenario",
        "3v1-fan",
        "--speedup",
        "2",
        "--json",
        cwd=ROOT,
        stdout=asyncio.subprocess.PIPE,
        stderr=asyncio.subprocess.PIPE,
        env={**os.environ, "COLUMNS": "250"},
    )
    assert proc.stderr is not None and proc.stdout is not None
    # The policy line comes just before the event loop starts; give it time to engage.
    line = await asyncio.wait_for(proc.stderr.readline(), 60)
    assert b"policy:" in line
    await asyncio.sleep(4.0)
    proc.send_signal(signal.SIGINT)
    out, _ = await asyncio.wait_for(proc.communicate(), 60)
    res = json.loads(out)
    assert res["outcome"] == "aborted" and "Ctrl-C" in res["reason"]
    assert sorted(res["held"]) == [1, 2, 3]
    assert proc.returncode == 1
