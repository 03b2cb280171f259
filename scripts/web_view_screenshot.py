"""docs/figures/web-view.png: the web view during a 5v2 engagement against the mock.

Starts ``swarmctl serve`` (embedded mock SITL, real time) on a free loopback port, opens
the page in Debian's headless chromium (Playwright, no browser download), starts an
engagement from the page with the token, waits ``--after`` seconds of engagement so
the trails show, and saves the page (palette-quantised PNG, to keep it small).

Usage: ``.venv/bin/python scripts/web_view_screenshot.py [--after 25] [--out PATH]``
"""

from __future__ import annotations

import argparse
import io
import os
import re
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

from PIL import Image
from playwright.sync_api import sync_playwright

ARGS = [
    "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
    "--disable-background-networking", "--disable-component-update", "--disable-sync",
]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--after", type=float, default=25.0, help="engagement seconds first")
    ap.add_argument("--seed", type=int, default=4)
    ap.add_argument("--out", type=Path, default=Path("docs/figures/web-view.png"))
    args = ap.parse_args()
    env = {k: v for k, v in os.environ.items() if not k.startswith("SWARMCTL_")}
    env |= {"COLUMNS": "200", "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen(
        [sys.executable, "-m", "swarmctl.cli", "serve", "--api", "127.0.0.1:0", "--token",
         "T", "--scenario", "5v2", "--policy", "heuristic", "--speedup", "1"],
        stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True, env=env,
    )
    found: list[str] = []
    ready = threading.Event()

    def read() -> None:
        assert proc.stderr is not None
        for line in proc.stderr:
            sys.stderr.write(line)
            m = re.search(r"API (http://127\.0\.0\.1:\d+)", line)
            if m and not found:
                found.append(m.group(1))
                ready.set()

    threading.Thread(target=read, daemon=True).start()
    try:
        if not ready.wait(120):
            raise SystemExit("swarmctl serve did not start")
        url = found[0]
        with sync_playwright() as p, tempfile.TemporaryDirectory() as profile:
            ctx = p.chromium.launch_persistent_context(
                profile, executable_path="/usr/bin/chromium", args=ARGS, headless=True,
                viewport={"width": 1360, "height": 820},
            )
            page = ctx.new_page()
            page.goto(url + "/")
            page.fill("#token", "T")
            page.fill("#start-seed", str(args.seed))
            page.click("#btn-start")
            page.wait_for_function(
                "document.querySelector('#state').textContent === 'running'", timeout=180_000
            )
            page.wait_for_function(
                f"(window.swarmView.frame.engagement.t_engagement_s || 0) >= {args.after}",
                timeout=int(args.after * 1000 * 10 + 60_000),
            )
            png = page.screenshot()
            ctx.close()
        img = Image.open(io.BytesIO(png)).convert("RGB")
        img = img.quantize(colors=256, method=Image.Quantize.FASTOCTREE)
        args.out.parent.mkdir(parents=True, exist_ok=True)
        img.save(args.out, optimize=True)
        print(f"{args.out}: {args.out.stat().st_size // 1024} KiB")
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(60)
        except subprocess.TimeoutExpired:
            proc.kill()
        time.sleep(0.1)


if __name__ == "__main__":
    main()
