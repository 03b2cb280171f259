"""The REST API fuzzed from its own OpenAPI schema (schemathesis) and the upload endpoint
fed mutated checkpoints (hypothesis), against a real uvicorn on a free loopback port.

Every answer is a 2xx or a specific 4xx (a JSON body that names the error), never a
5xx, and no bad request changes the active policy.
"""

from __future__ import annotations

import asyncio
import hashlib
import threading
from collections.abc import Iterator
from typing import Any

import httpx
import pytest
import schemathesis
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from policy_bytes import checkpoint_bytes

from swarmcore import load_scenario
from swarmctl.api.app import create_app
from swarmctl.api.host import EngagementHost
from swarmctl.api.plane import ControlPlane, ControlPlaneConfig
from swarmctl.hotswap import builtin_record

torch.set_num_threads(1)
pytestmark = pytest.mark.timeout(120)
SC = load_scenario("5v2")
TOKEN = "fuzz-token"
AUTH = {"authorization": f"Bearer {TOKEN}"}
SPECIFIC_4XX = {400, 401, 403, 404, 405, 409, 413, 415, 422}
GOOD = checkpoint_bytes(SC)
# One client for the module: httpx.get() builds a client, and with it an SSL context that
# loads the whole CA bundle, per call (0.15 s each, 110 of this file's 150 s under load).
HTTP = httpx.Client(timeout=10)

# The schema the app publishes (building the app runs nothing: no lifespan, no plane).
schema = schemathesis.openapi.from_dict(create_app(None).openapi())  # type: ignore[arg-type]


class _Server(threading.Thread):
    """The control plane (real uvicorn) in its own event loop, for sync fuzz tests."""

    def __init__(self) -> None:
        super().__init__(daemon=True)
        self.ready = threading.Event()
        self.url = ""
        self._loop: asyncio.AbstractEventLoop | None = None
        self._halt: asyncio.Event | None = None

    def run(self) -> None:
        asyncio.run(self._main())

    async def _main(self) -> None:
        self._loop = asyncio.get_running_loop()
        self._halt = asyncio.Event()
        cfg = ControlPlaneConfig(api_port=0, token=TOKEN)
        async with ControlPlane(EngagementHost(SC), builtin_record("heuristic", SC), cfg) as p:
            self.url = p.url or ""
            self.ready.set()
            await self._halt.wait()

    def close(self) -> None:
        if self._loop is not None and self._halt is not None:
            self._loop.call_soon_threadsafe(self._halt.set)
        self.join(10)


@pytest.fixture(scope="module")
def server() -> Iterator[_Server]:
    srv = _Server()
    srv.start()
    assert srv.ready.wait(30), "the control plane did not start"
    yield srv
    srv.close()


def _policy_id(url: str) -> str:
    return str(HTTP.get(f"{url}/policy").json()["id"])


def _specific(resp: Any) -> None:
    """2xx, or a 4xx from our list whose JSON body says what was wrong."""
    code = resp.status_code
    assert code < 500, (code, resp.text[:300])
    if code >= 400:
        assert code in SPECIFIC_4XX, (code, resp.text[:300])
        body = resp.json()
        assert ("error" in body and body.get("reason")) or body.get("detail"), body


FUZZ = settings(
    max_examples=6,
    deadline=None,
    derandomize=True,
    suppress_health_check=list(HealthCheck),
)


@schema.parametrize()
@FUZZ
def test_every_operation_answers_2xx_or_a_specific_4xx(case: Any, server: _Server) -> None:
    before = _policy_id(server.url)
    resp = case.call(base_url=server.url, headers=AUTH, timeout=30)
    _specific(resp)
    if not (200 <= resp.status_code < 300 and case.path.startswith("/policy")):
        assert _policy_id(server.url) == before, (case.method, case.path, resp.status_code)


@schema.parametrize()
@FUZZ
def test_without_a_token_nothing_mutates(case: Any, server: _Server) -> None:
    before = _policy_id(server.url)
    resp = case.call(base_url=server.url, timeout=30)
    _specific(resp)
    if case.method.upper() != "GET":
        # 400: a body FastAPI cannot decode at all (b"\x80") is refused before the token
        # dependency runs, like a 422; neither mutates (checked below).
        assert resp.status_code in (400, 401, 405, 422), (case.method, case.path, resp.status_code)
    assert _policy_id(server.url) == before


@st.composite
def mutated_checkpoints(draw: Any) -> bytes:
    buf = bytearray(GOOD)
    header_len = int.from_bytes(buf[:8], "little")
    kind = draw(st.sampled_from(["flip_header", "flip_any", "cut", "grow", "length", "junk"]))
    if kind == "flip_header":  # the length field and the JSON header: the parser's input
        for _ in range(draw(st.integers(1, 6))):
            i = draw(st.integers(0, 8 + header_len - 1))
            buf[i] = draw(st.integers(0, 255))
    elif kind == "flip_any":
        for _ in range(draw(st.integers(1, 20))):
            i = draw(st.integers(0, len(buf) - 1))
            buf[i] ^= 1 << draw(st.integers(0, 7))
    elif kind == "cut":
        buf = buf[: draw(st.integers(0, len(buf) - 1))]
    elif kind == "grow":
        buf += draw(st.binary(min_size=1, max_size=512))
    elif kind == "length":
        buf[:8] = draw(st.integers(0, 2**64 - 1)).to_bytes(8, "little")
    else:
        buf = bytearray(draw(st.binary(max_size=2048)))
    return bytes(buf)


@given(body=mutated_checkpoints())
@settings(max_examples=25, deadline=None, derandomize=True, suppress_health_check=list(HealthCheck))
def test_mutated_checkpoint_uploads(server: _Server, body: bytes) -> None:
    before = _policy_id(server.url)
    resp = HTTP.put(
        f"{server.url}/policy",
        content=body,
        headers=AUTH | {"content-type": "application/octet-stream"},
        timeout=30,
    )
    _specific(resp)
    if resp.status_code == 200:
        # A mutation that left a valid checkpoint (a flipped weight bit): it may fly.
        assert resp.json()["id"] == hashlib.sha256(body).hexdigest()
    else:
        assert 400 <= resp.status_code < 500
        assert _policy_id(server.url) == before
