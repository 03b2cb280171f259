"""Debian's chromium, headless, driven by Playwright, for the web view's browser test.

Playwright's own browser download is never used (``playwright install`` is not run):
the page is opened in ``/usr/bin/chromium`` with a fresh profile and every background
service off, so the only traffic is to the loopback server under test. ``make test``
installs Debian's chromium when it is missing; without it the test fails with a clear
message rather than skip.
"""

from __future__ import annotations

import contextlib
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

__all__ = ["CHROMIUM_ARGS", "chromium_binary", "chromium_context"]

CHROMIUM_ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]


def chromium_binary() -> str:
    for candidate in ("/usr/bin/chromium", shutil.which("chromium")):
        if candidate and Path(candidate).exists():
            return candidate
    raise RuntimeError(
        "chromium is not installed (apt-get install chromium; make test does)"
    )


@contextlib.contextmanager
def chromium_context(**options: Any) -> Iterator[Any]:
    """A Playwright browser context of a fresh chromium profile (sync API)."""
    from playwright.sync_api import sync_playwright

    binary = chromium_binary()
    with sync_playwright() as p, tempfile.TemporaryDirectory(prefix="chromium-") as profile:
        ctx = p.chromium.launch_persistent_context(
            profile, executable_path=binary, args=CHROMIUM_ARGS, headless=True, **options
        )
        try:
            yield ctx
        finally:
            ctx.close()
