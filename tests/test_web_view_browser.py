"""The web view in a real headless browser (Debian's chromium driven by Playwright)
against ``swarmctl serve`` with the embedded mock SITL, flying 5v2: the page loads from
the service, its buttons go through the REST API with the bearer token typed in
(refused without it), every vehicle appears and moves, and Stop ends the engagement."""

from __future__ import annotations

import math
import os
import re
import signal
import subprocess
import sys
import threading
from pathlib import Path
from typing import Any

import httpx
import pytest
from browser import chromium_context
from policy_bytes import checkpoint_bytes

from swarmcore import load_scenario

pytestmark = [pytest.mark.slow, pytest.mark.timeout(300)]
SC = load_scenario("5v2")
# Condition waits, in browser milliseconds: generous, the machine may be shared.
WAIT_MS = 120_000


class Serve:
    """``swarmctl serve`` on a free port; its stderr read in the background."""

    def __init__(self) -> None:
        env = {k: v for k, v in os.environ.items() if not k.startswith("SWARMCTL_")}
        env |= {"COLUMNS": "200", "OMP_NUM_THREADS": "1"}
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "swarmctl.cli", "serve", "--api", "127.0.0.1:0",
             "--token", "T", "--scenario", "5v2", "--policy", "heuristic",
             "--speedup", "1"],
            stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True, env=env,
        )
        self.lines: list[str] = []
        self.url_ready = threading.Event()
        self.url = ""
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        assert self.proc.stderr is not None
        for line in self.proc.stderr:
            self.lines.append(line)
            m = re.search(r"API (http://127\.0\.0\.1:\d+)", line)
            if m and not self.url:
                self.url = m.group(1)
                self.url_ready.set()

    def stop(self) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        return self.proc.wait(timeout=120)


def _wait(page: Any, js: str, what: str, arg: Any = None) -> None:
    """``page.wait_for_function(js)``; on timeout, what the page showed."""
    from playwright.sync_api import TimeoutError as PageTimeout

    try:
        page.wait_for_function(js, arg=arg, timeout=WAIT_MS)
    except PageTimeout:
        shown = {k: page.inner_text(k) for k in ("#state", "#outcome", "#msg", "#vehicles")}
        events = page.inner_text("#events")[-1500:]
        raise AssertionError(f"{what}: never; the page showed {shown}; events {events}") from None


def _positions(page: Any) -> dict[int, tuple[float, float]]:
    """sysid -> (E, N) as the vehicle table shows them."""
    rows = page.eval_on_selector_all(
        "#vehicles tbody tr",
        "rows => rows.map(r => [r.dataset.sysid, "
        "[...r.querySelectorAll('td.pos')].map(td => td.textContent)])",
    )
    out: dict[int, tuple[float, float]] = {}
    for sysid, cells in rows:
        if len(cells) == 3 and cells[0] != "–":
            out[int(sysid)] = (float(cells[0]), float(cells[1]))
    return out


def test_web_view_shows_5v2_moving_and_stops_it(tmp_path: Path) -> None:
    serve = Serve()
    try:
        assert serve.url_ready.wait(120), f"serve did not start: {''.join(serve.lines)}"
        ckpt = tmp_path / "p.safetensors"
        ckpt.write_bytes(checkpoint_bytes(SC, seed=3))
        with chromium_context(viewport={"width": 1400, "height": 860}) as ctx:
            page = ctx.new_page()
            errors: list[str] = []
            page.on("pageerror", lambda e: errors.append(str(e)))
            page.goto(serve.url + "/")
            assert page.title().startswith("swarmctl")
            _wait(page, "document.querySelector('#conn').classList.contains('live')", "live")
            assert page.inner_text("#state") == "idle"

            # Without the token the API refuses, and the page says why.
            page.click("#btn-start")
            _wait(page, "document.querySelector('#msg').textContent.includes('401')", "401")
            assert "missing bearer token" in page.inner_text("#msg")
            page.fill("#token", "T")

            # Upload a checkpoint and roll it back, through the page.
            page.set_input_files("#policy-file", str(ckpt))
            page.click("#btn-upload")
            _wait(page, "document.querySelector('#msg').textContent.includes('flies from')", "up")
            assert httpx.get(serve.url + "/policy").json()["name"].startswith("brnn:")
            page.click("#btn-rollback")
            _wait(
                page,
                "document.querySelector('#msg').textContent.includes('rolled back to heuristic')",
                "rollback",
            )
            assert httpx.get(serve.url + "/policy").json()["name"] == "heuristic"

            page.fill("#start-seed", "4")
            page.click("#btn-start")
            _wait(
                page,
                "document.querySelector('#state').textContent === 'running' && "
                "document.querySelectorAll('#vehicles tbody tr').length === 7 && "
                "document.querySelector('#plan').dataset.vehicles === '7'",
                "7 vehicles in a running engagement",
            )
            first = _positions(page)
            assert sorted(first) == [1, 2, 3, 4, 5, 101, 102]
            assert page.inner_text("#scenario") == SC.label

            # Every vehicle moves on the page (more than 5 m from where it was first seen).
            _wait(
                page,
                """(first) => {
                  const rows = [...document.querySelectorAll('#vehicles tbody tr')];
                  return rows.length === 7 && rows.every(r => {
                    const c = [...r.querySelectorAll('td.pos')].map(td => +td.textContent);
                    const f = first[r.dataset.sysid];
                    return f && Math.hypot(c[0] - f[0], c[1] - f[1]) > 5;
                  });
                }""",
                "every vehicle moved 5 m",
                arg={str(k): v for k, v in first.items()},
            )
            later = _positions(page)
            assert all(math.dist(first[s], later[s]) > 5 for s in first)
            # Trails: the page has kept several positions of each vehicle.
            n_track = page.evaluate(
                "Math.min(...[...window.swarmView.tracks.values()].map(t => t.length))"
            )
            assert n_track >= 3
            assert page.inner_text("#events").count("engaged") >= 1

            # Stop from the page: the engagement ends, and the page shows how.
            page.click("#btn-stop")
            _wait(page, "document.querySelector('#state').textContent === 'finished'", "stop")
            assert "ABORTED" in page.inner_text("#outcome")
            assert "stopped over REST" in page.inner_text("#outcome")
            st = httpx.get(serve.url + "/status").json()["engagement"]
            assert st["state"] == "finished" and st["reason"] == "stopped over REST"
            assert errors == []
        assert serve.stop() == 0, "".join(serve.lines)
        assert any("engagement ended: aborted: stopped over REST" in ln for ln in serve.lines)
    finally:
        print("swarmctl serve said:\n" + "".join(serve.lines))  # shown when the test fails
        if serve.proc.poll() is None:
            serve.proc.kill()
            serve.proc.wait()
