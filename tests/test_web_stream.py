"""The web view's server-sent event stream against a real uvicorn and an engagement
against the embedded mock SITL: what a frame says, that the feed keeps to its rate, that
a viewer which stops reading is skipped then dropped while the tick and the other
viewers go on, and that a stopping server ends the open streams."""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import json
import math
import socket
import statistics
from collections.abc import AsyncIterator, Callable
from typing import Any

import httpx
import pytest
import torch
import uvicorn

from swarmcore import load_scenario
from swarmctl.api.app import create_app
from swarmctl.api.host import EngagementHost
from swarmctl.api.launchers import embedded_launcher
from swarmctl.api.models import StartEngagement
from swarmctl.api.plane import ControlPlane, ControlPlaneConfig
from swarmctl.api.web import WebFeed
from swarmctl.engagement import EngagementConfig
from swarmctl.hotswap import builtin_record
from swarmctl.protocol import CommandPolicy

torch.set_num_threads(1)
pytestmark = pytest.mark.timeout(180)
SC = load_scenario("3v1-fan")
FAST = EngagementConfig(
    discover_timeout_s=8.0, position_timeout_s=8.0, commands=CommandPolicy(timeout_s=4.0)
)


async def frames(c: httpx.AsyncClient) -> AsyncIterator[dict[str, Any]]:
    """The JSON frames of ``/web/stream``, parsed as an EventSource would."""
    async with c.stream("GET", "/web/stream") as r:
        assert r.status_code == 200
        assert r.headers["content-type"].startswith("text/event-stream")
        data: list[str] = []
        async for line in r.aiter_lines():
            if line.startswith("data: "):
                data.append(line[6:])
            elif line == "" and data:
                yield json.loads("\n".join(data))
                data = []


async def until_frame(c: httpx.AsyncClient, pred: Any, what: str, limit_s: float = 90) -> Any:
    last = None
    try:
        async with asyncio.timeout(limit_s):
            async for f in frames(c):
                last = f
                if pred(f):
                    return f
    except TimeoutError:
        pass
    raise AssertionError(f"{what}: never; last frame {last}")


def _running(n: int) -> Any:
    return lambda f: f["engagement"]["state"] == "running" and f["live"] and len(
        [v for v in f["vehicles"] if v["pos_enu_m"] is not None]
    ) == n


def feed_of(plane: ControlPlane) -> WebFeed:
    assert plane.server is not None
    return plane.server.config.app.state.web  # type: ignore[no-any-return]


async def test_frames_show_the_engagement_and_keep_to_the_rate(
    paced_lockstep: Callable[[float], None],
) -> None:
    # The paced lockstep clock (at most 2x real time): a loaded host slows the
    # engagement down instead of making its telemetry stale.
    paced_lockstep(2.0)
    host = EngagementHost(SC, launcher=embedded_launcher(speedup="max", config=FAST))
    cfg = ControlPlaneConfig(api_port=0, token="T")
    async with ControlPlane(host, builtin_record("heuristic", SC), cfg) as plane:
        async with httpx.AsyncClient(base_url=plane.url, timeout=30) as c:
            # The page and its assets come from the package, nothing from elsewhere.
            page = await c.get("/")
            assert page.status_code == 200 and "text/html" in page.headers["content-type"]
            assert "/static/app.js" in page.text and "http" not in page.text.split("<body>")[1]
            for asset in ("app.js", "style.css"):
                r = await c.get(f"/static/{asset}")
                assert r.status_code == 200 and len(r.content) > 500
                assert "https://" not in r.text and "http://" not in r.text
            # Before any engagement: a frame says so, with the default scenario's arena.
            f0 = await until_frame(c, lambda f: True, "first frame")
            assert f0["engagement"]["state"] == "idle" and f0["vehicles"] == []
            assert f0["arena"]["radius_m"] == SC.arena.radius_m and not f0["live"]

            await host.start(StartEngagement(seed=1), plane.policies)
            f = await until_frame(c, _running(4), "4 vehicles in a running engagement")
            assert f["arena"]["capture_radius_m"] == SC.capture.radius_m
            assert f["arena"]["fence_radius_m"] == pytest.approx(
                SC.arena.radius_m - host.controller().safety.config.fence_margin_m  # type: ignore[union-attr]
            )
            assert f["policy"]["name"] == "heuristic" and f["loop"]["rate_hz"] == 10.0
            by_id = {v["sysid"]: v for v in f["vehicles"]}
            assert sorted(by_id) == [1, 2, 3, 101]
            for s in (1, 2, 3):
                p = by_id[s]
                assert p["role"] == "pursuer" and p["mode"] == "OFFBOARD" and p["in_team"]
                assert p["member"] == "active"
                assert p["hb_age_s"] is not None and 0 <= p["hb_age_s"] < 3
                assert all(math.isfinite(x) for x in p["pos_enu_m"])
            assert by_id[101]["role"] == "evader" and by_id[101]["active"]
            assert any(e["kind"] == "engaged" for e in f["events"])

            # A few seconds on: every vehicle has moved, pursuers receive setpoints, and
            # frames come no faster than the feed's rate.
            feed = feed_of(plane)
            seen: list[dict[str, Any]] = []

            def moved_m(g: dict[str, Any]) -> dict[int, float]:
                now = {v["sysid"]: v["pos_enu_m"] for v in g["vehicles"]}
                return {s: math.dist(v["pos_enu_m"][:2], now[s][:2]) for s, v in by_id.items()}

            try:
                async with asyncio.timeout(90):  # a condition: a slow host takes longer
                    async for g in frames(c):
                        seen.append(g)
                        ready = len(seen) >= 12 and g["loop"]["tick_hz"] > 0
                        if ready and min(moved_m(g).values()) > 1.0:
                            break
            except TimeoutError:
                moved = moved_m(seen[-1]) if seen else {}
                raise AssertionError(f"{len(seen)} frames, moved {moved}") from None
            last = {v["sysid"]: v for v in seen[-1]["vehicles"]}
            for s, v in by_id.items():
                moved = math.dist(v["pos_enu_m"][:2], last[s]["pos_enu_m"][:2])
                assert moved > 1.0, f"vehicle {s} did not move ({moved:.2f} m)"
            assert all(last[s]["setpoint_hz"] > 0 for s in (1, 2, 3))
            seqs = [g["seq"] for g in seen]
            assert seqs == sorted(seqs)
            # (the first frame of a connection is immediate; the feed's follow its own
            # schedule, not the tick's 20 Hz of wall time at 2x: a loaded machine may
            # delay one frame, so the median gap is what is checked)
            gaps = [b["t_unix_s"] - a["t_unix_s"] for a, b in itertools.pairwise(seen[1:])]
            assert statistics.median(gaps) >= 0.8 / feed.rate_hz, gaps

            # Stopping the engagement shows in the stream with its outcome.
            await host.stop()
            f = await until_frame(c, lambda f: f["engagement"]["state"] == "finished", "end")
            assert f["engagement"]["outcome"] == "aborted"
            assert f["engagement"]["reason"] == "stopped over REST"
            assert not f["live"] and len(f["vehicles"]) == 4  # the final picture stays

        # A stream still open when the service stops is ended, not waited for forever.
        async with httpx.AsyncClient(base_url=plane.url, timeout=30) as c2:
            stream = frames(c2)
            await anext(stream)
            feed_of(plane).close()
            with pytest.raises(StopAsyncIteration):
                async with asyncio.timeout(30):
                    while True:
                        await anext(stream)


@contextlib.asynccontextmanager
async def small_buffer_server(
    plane: ControlPlane, rate_hz: float
) -> AsyncIterator[tuple[str, WebFeed]]:
    """The app under a real uvicorn whose connections have small send buffers (the
    listening socket's SO_SNDBUF is inherited), so a viewer that stops reading backs
    up after a few frames instead of after megabytes."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 4096)
    sock.bind(("127.0.0.1", 0))
    app = create_app(plane, web_rate_hz=rate_hz)
    server = uvicorn.Server(uvicorn.Config(app, log_level="warning", lifespan="on"))
    task = asyncio.create_task(server.serve(sockets=[sock]))
    try:
        async with asyncio.timeout(30):
            while not server.started:
                await asyncio.sleep(0.01)
        app.state.web.drop_after = 8
        yield f"http://127.0.0.1:{sock.getsockname()[1]}", app.state.web
    finally:
        app.state.web.close()
        server.should_exit = True
        await task
        sock.close()


async def test_a_stalled_viewer_is_skipped_then_dropped_and_stalls_nothing(
    paced_lockstep: Callable[[float], None],
) -> None:
    # Paced lockstep (2x at most), not a 2x scaled clock: under load the scaled engagement
    # starved before it ran (no COMMAND_ACK for its mode switches, heartbeats 160 s old).
    paced_lockstep(2.0)
    host = EngagementHost(SC, launcher=embedded_launcher(speedup="max", config=FAST))
    cfg = ControlPlaneConfig(api_port=None)  # the app runs under our own uvicorn below
    async with ControlPlane(host, builtin_record("heuristic", SC), cfg) as plane, \
            small_buffer_server(plane, rate_hz=20.0) as (url, feed), \
            httpx.AsyncClient(base_url=url, timeout=30) as c:
        await host.start(StartEngagement(seed=1), plane.policies)
        await until_frame(c, _running(4), "running")

        # The stalled viewer: asks for the stream, then never reads a byte.
        _, port = url.rsplit(":", 1)
        slow = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        slow.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 2048)
        await asyncio.get_running_loop().sock_connect(slow, ("127.0.0.1", int(port)))
        slow.setblocking(False)
        slow.send(b"GET /web/stream HTTP/1.1\r\nhost: x\r\naccept: text/event-stream\r\n\r\n")
        try:
            ctl = host.controller()
            assert ctl is not None
            ticks0 = ctl.stats.ticks
            # A live viewer beside it keeps getting fresh frames the whole time.
            got: list[int] = []
            try:
                async with asyncio.timeout(120):
                    async for f in frames(c):
                        got.append(f["seq"])
                        if feed.stats.dropped >= 1 and len(got) >= 10:
                            break
            except TimeoutError:
                raise AssertionError(
                    f"the stalled viewer was never dropped: {feed.as_dict()}"
                ) from None
            assert feed.stats.skipped >= feed.drop_after  # skipped before it was dropped
            assert len(feed.viewers) == 1  # the live one
            assert got == sorted(got) and len(set(got)) == len(got)
            assert ctl.stats.ticks > ticks0 and host.state == "running"
        finally:
            slow.close()
        await host.stop()
