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
from typer.testing import CliRunner

from sitl_mock.mavlink import MockSitl
from swarmcore.clock import ScaledClock
from swarmcore.scenario import load_scenario
from swarmctl.cli import app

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
        "max",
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


def test_bad_arguments_are_refused_clearly() -> None:
    """In this process (the same typer app the command runs): four refusals, no four
    interpreter starts."""
    for argv, words in (
        (["--connect", "serial:/dev/ttyS0"], "udpin:HOST:PORT"),
        (
            ["--connect", "udpin:127.0.0.1:14550", "--speedup", "max"],
            "--speedup: max (lockstep) needs the embedded mock",
        ),
        (["--policy", "nonsense"], "unknown policy"),
        (["--scenario", "3v1-fan", "--pursuers", "1,2"], "embedded mock numbers its own"),
    ):
        r = CliRunner().invoke(app, ["engage", *argv])
        assert r.exit_code == 2 and words in " ".join(r.output.split()), (argv, r.output)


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


async def test_ctrl_c_holds_every_pursuer(tmp_path: Path) -> None:
    """Ctrl-C once the pursuers fly (their setpoints in the record, a condition, not a
    sleep) against an engagement that cannot end by itself first (no capture, 600 s)."""
    text = load_scenario("3v1-fan").to_toml().replace("radius_m = 25.0", "radius_m = 0.01")
    text = text.replace("max_time_s = 120.0", "max_time_s = 600.0")
    sc = tmp_path / "endless.toml"
    sc.write_text(text.replace('name = "3v1-fan"', 'name = "endless"'), encoding="utf-8")
    rec = tmp_path / "rec"
    proc = await asyncio.create_subprocess_exec(
        sys.executable, "-m", "swarmctl.cli", "engage", "--scenario", str(sc),
        "--speedup", "max", "--policy", "heuristic", "--json", "--record", str(rec),
        cwd=ROOT,
        stdout=asyncio.subprocess.PIPE,
        stderr=asyncio.subprocess.PIPE,
        env={**os.environ, "COLUMNS": "250"},
    )  # fmt: skip
    assert proc.stdout is not None
    try:
        async with asyncio.timeout(90):
            while _setpoints(rec / "engagement.tlog") < 3 * 20:  # 2 s of engaged ticks
                await asyncio.sleep(0.1)
        proc.send_signal(signal.SIGINT)
        out, _ = await asyncio.wait_for(proc.communicate(), 60)
    finally:
        if proc.returncode is None:
            proc.kill()
            await proc.wait()
    res = json.loads(out)
    assert res["outcome"] == "aborted" and "Ctrl-C" in res["reason"]
    assert sorted(res["held"]) == [1, 2, 3]
    assert res["duration_s"] < 590.0  # stopped by the signal, not by the clock
    assert proc.returncode == 1


def _setpoints(tlog: Path) -> int:
    """SET_ATTITUDE_TARGET frames in the record so far (0 before it exists)."""
    if not tlog.exists():
        return 0
    data = tlog.read_bytes()
    n, i = 0, 0
    while i + 8 < len(data):  # [8-byte stamp][MAVLink 2 frame]
        if data[i + 8] != 0xFD or i + 8 + 12 > len(data):
            break
        end = i + 8 + 12 + data[i + 9] + (13 if data[i + 10] & 1 else 0)
        if end > len(data):
            break
        msgid = int.from_bytes(data[i + 15 : i + 18], "little")
        n += msgid == 82  # SET_ATTITUDE_TARGET
        i = end
    return n
