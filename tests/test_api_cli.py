"""The CLI of the control plane as users run it, in subprocesses: ``swarmctl serve``
(config file, SIGTERM holds every pursuer), ``swarmctl policy push|show|rollback``, and
``swarmctl engage --api --token --mqtt`` with a push mid-engagement.

The engagements fly in lockstep (``--speedup max``, ``speedup = "max"``) paced at real
time (``paced_swarmctl.py``): the test talks to them in real time, and a loaded host must
not starve them. At speedup 1 on the wall clock, under load, the embedded mock and bridge
starved and the engagement ended on its own before the test spoke (the service was gone
when the push came: "connection refused", and earlier "held []").
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
from mosquitto import Mosquitto, free_tcp_port, running_broker
from policy_bytes import checkpoint_bytes
from test_hotswap_validation import _nan

from swarmcore import load_scenario

pytestmark = [pytest.mark.slow, pytest.mark.timeout(180)]
SWARMCTL = str(Path(sys.executable).with_name("swarmctl"))
#: ``swarmctl`` with its lockstep clock paced at real time (1 simulated second a second)
PACED = [sys.executable, str(Path(__file__).with_name("paced_swarmctl.py")), "1"]
_BASE = load_scenario("3v1-fan")
# A wide arena: no escape while the tests push random-weight policies.
SC = _BASE.model_copy(update={"arena": _BASE.arena.model_copy(update={"radius_m": 6000.0})})


def _scenario_file(tmp_path: Path) -> Path:
    path = tmp_path / "wide-3v1.toml"
    path.write_text(SC.to_toml())
    return path


@pytest.fixture
def broker() -> Iterator[Mosquitto]:
    with running_broker() as b:
        yield b


def _env() -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("SWARMCTL_")}
    return env | {"COLUMNS": "200"}


def _cli(*args: str, token: str | None = "T", url: str) -> subprocess.CompletedProcess[str]:
    extra = ["--url", url] + (["--token", token] if token else [])
    return subprocess.run(
        [SWARMCTL, *args, *extra], capture_output=True, text=True, timeout=60, env=_env()
    )


def _wait_status(url: str, pred: Any, timeout_s: float = 180.0) -> dict[str, Any]:
    # Patient: the service's start-up (imports, torch) took over 60 s on a loaded host.
    deadline = time.monotonic() + timeout_s
    last: Any = None
    while time.monotonic() < deadline:
        try:
            last = httpx.get(url + "/status", timeout=5).json()
            if pred(last):
                return last
        except httpx.HTTPError:
            pass
        time.sleep(0.1)
    raise AssertionError(f"status never matched; last {last}")


def test_serve_push_show_rollback_and_sigterm(tmp_path: Path) -> None:
    port = free_tcp_port()
    url = f"http://127.0.0.1:{port}"
    cfg = tmp_path / "swarmctl.toml"
    cfg.write_text(
        f'[api]\nport = {port}\n[engagement]\nscenario = "{_scenario_file(tmp_path)}"\n'
        'speedup = "max"\npolicy = "heuristic"\n'
        "autostart = true\n"
    )
    good, bad = tmp_path / "good.safetensors", tmp_path / "bad.safetensors"
    good.write_bytes(checkpoint_bytes(SC, seed=4))
    bad.write_bytes(checkpoint_bytes(SC, tensor_edit=_nan))
    env = _env() | {"SWARMCTL_TOKEN": "T"}
    records = tmp_path / "records"
    proc = subprocess.Popen(
        [*PACED, "serve", "--config", str(cfg), "--record", str(records)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
    )
    try:
        _wait_status(url, lambda s: s["engagement"]["state"] == "running")
        r = _cli("policy", "push", str(good), url=url)
        assert r.returncode == 0, r.stderr
        assert "brnn:" in r.stdout
        shown = json.loads(_cli("policy", "show", "--json", url=url, token=None).stdout)
        assert shown["source"] == "upload" and shown["previous_id"] == "builtin:heuristic"
        r = _cli("policy", "push", str(bad), url=url)
        assert r.returncode == 1 and "422 non_finite_weights" in r.stderr and "NaN" in r.stderr
        r = _cli("policy", "rollback", "--json", url=url)
        assert r.returncode == 0 and json.loads(r.stdout)["id"] == "builtin:heuristic"
        st = _wait_status(url, lambda s: s["policy_applied"])
        assert st["engagement"]["state"] == "running", st["engagement"]
        assert st["engagement"]["policy"] == "heuristic" and st["swaps"] == 2
        proc.send_signal(signal.SIGTERM)
        _out, err = proc.communicate(timeout=60)
    finally:
        proc.kill()
        proc.wait()
    assert proc.returncode == 0, err
    assert "SIGTERM: stopping" in err
    assert "service stopping (SIGTERM); held [1, 2, 3]" in err
    # The flight record was completed on the way out.
    (folder,) = records.iterdir()
    result = json.loads((folder / "result.json").read_text())
    assert result["held"] == [1, 2, 3] and result["outcome"] == "aborted"
    assert (folder / "engagement.tlog").stat().st_size > 0
    assert (folder / "trajectory.png").stat().st_size > 0


@pytest.mark.parametrize(
    ("argv", "words"),
    [
        (["serve", "--api", "0.0.0.0:8080"], "without a token"),
        (["engage", "--api", "0.0.0.0:8080"], "without a token"),
        (["engage", "--api", "localhost"], "expected HOST:PORT"),
        (["engage", "--mqtt", "http://x"], "scheme must be mqtt"),
        (["serve", "--mqtt", "mqtt://"], "no host"),
    ],
)
def test_bad_control_plane_options_exit_2(
    argv: list[str], words: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    from typer.testing import CliRunner

    from swarmctl.cli import app

    monkeypatch.delenv("SWARMCTL_TOKEN", raising=False)
    r = CliRunner().invoke(app, argv)
    assert r.exit_code == 2 and words in r.output, r.output


def test_policy_cli_without_a_service() -> None:
    from typer.testing import CliRunner

    from swarmctl.cli import app

    url = f"http://127.0.0.1:{free_tcp_port()}"
    r = CliRunner().invoke(app, ["policy", "show", "--url", url])
    assert r.exit_code == 1 and "cannot reach the service" in r.output


def test_engage_with_api_and_mqtt_push_mid_engagement(broker: Mosquitto, tmp_path: Path) -> None:
    import asyncio

    from test_mqtt_publisher import recording

    port = free_tcp_port()
    url = f"http://127.0.0.1:{port}"
    ckpt = tmp_path / "p.safetensors"
    ckpt.write_bytes(checkpoint_bytes(SC, seed=6))

    async def scenario() -> tuple[int, dict[str, Any], list[dict[str, Any]]]:
        async with recording(broker, fleet="default") as rec:
            proc = await asyncio.create_subprocess_exec(
                *PACED, "engage", "--scenario", str(_scenario_file(tmp_path)),
                "--policy", "heuristic",
                "--speedup", "max", "--api", f"127.0.0.1:{port}", "--token", "T",
                "--mqtt", broker.url, "--json",
                stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=_env(),
            )
            await asyncio.to_thread(
                _wait_status, url, lambda s: s["engagement"]["state"] == "running"
            )
            r = await asyncio.to_thread(_cli, "policy", "push", str(ckpt), url=url)
            assert r.returncode == 0, r.stderr
            st = await asyncio.to_thread(_wait_status, url, lambda s: s["policy_applied"])
            assert st["engagement"]["policy"].startswith("brnn:")
            await rec.wait_for(lambda t, b: t.endswith("/events") and b["kind"] == "swap")
            r2 = await asyncio.to_thread(
                httpx.post, url + "/engagements/current/stop",
                headers={"authorization": "Bearer T"}, timeout=60,
            )
            assert r2.status_code == 200
            out, _err = await asyncio.wait_for(proc.communicate(), 60)
            await rec.wait_for(lambda t, b: t.endswith("/status") and b["state"] == "offline")
            events = [b for t, b, _ in rec.messages if t.endswith("/events")]
            return proc.returncode or 0, json.loads(out), events

    code, result, events = asyncio.run(scenario())
    holds = [e for e in result["events"] if e["kind"].startswith("hold")]
    assert result["reason"] == "stopped over REST", result["events"]
    assert result["held"] == [1, 2, 3], holds
    assert result["policy"].startswith("brnn:") and result["loop"]["policy_errors"] == 0
    kinds = [e["kind"] for e in events]
    assert kinds.index("engagement_started") < kinds.index("swap") < kinds.index("engagement_ended")
    assert code == 1  # an aborted engagement exits 1, as without the API


def test_engage_with_api_holds_every_pursuer_on_ctrl_c(tmp_path: Path) -> None:
    port = free_tcp_port()
    url = f"http://127.0.0.1:{port}"
    proc = subprocess.Popen(
        [*PACED, "engage", "--scenario", str(_scenario_file(tmp_path)), "--policy",
         "heuristic", "--speedup", "max", "--api", f"127.0.0.1:{port}", "--json"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=_env(),
    )
    try:
        _wait_status(url, lambda s: s["engagement"]["state"] == "running")
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=60)
    finally:
        proc.kill()
        proc.wait()
    result = json.loads(out)
    holds = [e for e in result["events"] if e["kind"].startswith("hold")]
    assert result["outcome"] == "aborted", (result["reason"], result["events"], err[-2000:])
    assert result["held"] == [1, 2, 3], (holds, result["events"], err[-2000:])
