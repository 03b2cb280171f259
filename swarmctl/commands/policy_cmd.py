"""``swarmctl policy push|show|rollback``: the hot-swap client of a running service.

It talks to the REST API of ``swarmctl serve`` or ``swarmctl engage --api`` (``--url``,
default ``$SWARMCTL_URL`` or http://127.0.0.1:8080) with the bearer token (``--token``
or ``$SWARMCTL_TOKEN``). A refused upload prints the server's specific reason and exits 1.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.console import Console

from swarmctl.commands._common import fail

policy_app = typer.Typer(
    name="policy", help="Show, hot-swap or roll back the policy of a running service.",
    no_args_is_help=True,
)

DEFAULT_URL = "http://127.0.0.1:8080"
UrlOpt = Annotated[
    str | None, typer.Option("--url", help="The service's API (default $SWARMCTL_URL or :8080).")
]
TokenOpt = Annotated[
    str | None, typer.Option("--token", help="Bearer token (default $SWARMCTL_TOKEN).")
]
JsonOpt = Annotated[bool, typer.Option("--json", help="Print the server's JSON answer.")]


def _request(method: str, path: str, url: str | None, token: str | None, **kw: Any) -> Any:
    import httpx

    base = (url or os.environ.get("SWARMCTL_URL") or DEFAULT_URL).rstrip("/")
    token = token or os.environ.get("SWARMCTL_TOKEN")
    headers = dict(kw.pop("headers", {}))
    if token:
        headers["authorization"] = f"Bearer {token}"
    try:
        r = httpx.request(method, base + path, headers=headers, timeout=60.0, **kw)
    except httpx.HTTPError as exc:
        fail(f"cannot reach the service at {base}: {exc}", code=1)
    try:
        body = r.json()
    except ValueError:
        body = {"error": f"http_{r.status_code}", "reason": r.text[:200]}
    if r.status_code >= 400:
        reason = body.get("reason") if isinstance(body, dict) else None
        code = body.get("error") if isinstance(body, dict) else None
        fail(f"{r.status_code} {code or ''}: {reason or body}", code=1)
    return body


def _print(body: dict[str, Any], as_json: bool) -> None:
    if as_json:
        print(json.dumps(body))
        return
    out = Console()
    meta = body.get("metadata", {})
    out.print(f"[bold]{body['name']}[/] ({body['source']})", highlight=False)
    out.print(f"  id: {body['id']}", highlight=False)
    if meta.get("scenario"):
        sc = meta["scenario"]
        out.print(f"  trained for: {sc.get('name')}@v{sc.get('version')}", highlight=False)
    if body.get("previous_id"):
        out.print(f"  rollback would restore: {body['previous_id']}", highlight=False)
    hist = body.get("history", [])
    if hist:
        last = hist[-1]
        out.print(
            f"  swaps: {len(hist)}; last: {last['action']} {last['from_id'][:16]} -> "
            f"{last['to_id'][:16]} (tick {last['tick']})",
            highlight=False,
        )


@policy_app.command("push")
def push(
    path: Annotated[Path, typer.Argument(help="The checkpoint (.safetensors) to fly.")],
    url: UrlOpt = None,
    token: TokenOpt = None,
    as_json: JsonOpt = False,
) -> None:
    """Upload a checkpoint: validated by the service, flown from the next control tick."""
    try:
        data = path.read_bytes()
    except OSError as exc:
        fail(f"cannot read {path}: {exc.strerror}")
    body = _request(
        "PUT", "/policy", url, token, content=data,
        headers={"content-type": "application/octet-stream"},
    )
    _print(body, as_json)


@policy_app.command("show")
def show(url: UrlOpt = None, token: TokenOpt = None, as_json: JsonOpt = False) -> None:
    """The active policy: id (sha256), metadata, when it was loaded, the swap history."""
    _print(_request("GET", "/policy", url, token), as_json)


@policy_app.command("rollback")
def rollback(url: UrlOpt = None, token: TokenOpt = None, as_json: JsonOpt = False) -> None:
    """Fly the previous policy again."""
    _print(_request("POST", "/policy/rollback", url, token), as_json)


def register(app: typer.Typer) -> None:
    app.add_typer(policy_app, name="policy")
