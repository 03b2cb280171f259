"""``swarmctl serve``: the long-running service (REST API, MQTT, engagements on request).

Configured by ``swarmctl.toml`` (``--config``), environment variables overriding the
file and options overriding both (see :mod:`swarmctl.config`). Engagements are started
and stopped over REST (``POST /engagements``), or one at start with ``--autostart``.
SIGTERM and SIGINT stop the service cleanly: the flying engagement puts every pursuer
it commanded on hold (confirmed by the vehicles), its flight record (``--record``) is
closed and completed, then the API stops and the MQTT status turns "offline".
"""

from __future__ import annotations

import asyncio
import logging
import signal
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.console import Console

from swarmctl.commands._common import fail

log = logging.getLogger(__name__)


def build_launcher(settings: Any, scenario: Any, err: Console) -> Any:
    """serve's launcher: the spec of ``settings`` (the embedded mock, or the configured
    links) checked against the default ``scenario`` (exit 2 naming the key as the file
    writes it; each engagement is checked again when it starts)."""
    from swarmctl.api.launchers import SpecLauncher
    from swarmctl.config import toml_name
    from swarmctl.spec import SpecError

    try:
        spec = settings.spec()
        spec.resolve(scenario)
    except SpecError as exc:
        fail(exc.render(toml_name))
    if not spec.safety.enabled:
        err.print(
            "[bold red]WARNING: safety.enabled = false: the safety layer is OFF. No "
            "geofence, no pursuer separation: the policy's commands go to the vehicles "
            "unchanged.[/]"
        )
    return SpecLauncher(spec)


async def _serve(settings: Any, err: Console) -> int:
    from swarmctl.api.host import EngagementHost
    from swarmctl.api.models import StartEngagement
    from swarmctl.api.plane import ControlPlane, ControlPlaneConfig
    from swarmctl.hotswap import builtin_record

    eng, veh = settings.engagement, settings.vehicles
    from swarmctl.commands._common import scenario_or_exit

    scenario = scenario_or_exit(eng.scenario)
    from policy.registry import PolicySpecError
    from swarmctl.spec import default_policy

    policy = eng.policy or default_policy(scenario.name)[0]
    try:
        record = builtin_record(policy, scenario)
    except PolicySpecError as exc:
        fail(f"engagement.policy: {exc}")
    launcher = build_launcher(settings, scenario, err)
    host = EngagementHost(scenario, launcher=launcher)
    cfg = ControlPlaneConfig(
        api_host=settings.api.host,
        api_port=settings.api.port if settings.api.enabled else None,
        token=settings.token,
        mqtt_url=settings.mqtt.url,
        fleet=settings.mqtt.fleet,
        state_rate_hz=settings.mqtt.state_rate_hz,
        mqtt_queue_size=settings.mqtt.queue_size,
        max_upload_bytes=settings.api.max_upload_bytes,
    )

    def report(ev: Any) -> None:
        if ev.kind == "ended":
            res = host.result
            held = res.held if res is not None else []
            err.print(f"engagement ended: {ev.text}; held {held}", highlight=False)
            mock = getattr(launcher, "last_mock_counters", None)
            if mock and mock.get("faults"):
                err.print(f"  mock faults injected: {mock['faults']}", highlight=False)

    host.event_sinks.append(report)
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    received: list[str] = []

    def on_signal(sig: signal.Signals) -> None:
        received.append(sig.name)
        stop.set()

    for sig in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(sig, on_signal, sig)
    try:
        async with ControlPlane(host, record, cfg) as plane:
            where = plane.url or "(no REST API)"
            mqtt = f", MQTT {cfg.mqtt_url} fleet {cfg.fleet}" if cfg.mqtt_url else ""
            mode = f"links {', '.join(veh.connect)}" if veh.connect else "embedded mock SITL"
            err.print(
                f"swarmctl serve: API {where}{mqtt}; {mode}; scenario {scenario.label}; "
                f"policy {record.name}",
                highlight=False,
            )
            if eng.autostart:
                await host.start(StartEngagement(), plane.policies)
            await stop.wait()
            err.print(f"{received[0]}: stopping", highlight=False)
            if host.flying:
                await host.stop(f"service stopping ({received[0]})")
    finally:
        for sig in (signal.SIGTERM, signal.SIGINT):
            loop.remove_signal_handler(sig)
    return 0


def serve(
    config: Annotated[
        Path | None, typer.Option("--config", help="swarmctl.toml (see deploy/swarmctl.toml).")
    ] = None,
    api: Annotated[
        str | None, typer.Option("--api", help="REST bind HOST:PORT (default 127.0.0.1:8080).")
    ] = None,
    token: Annotated[
        str | None,
        typer.Option("--token", help="Bearer token for mutating calls (or SWARMCTL_TOKEN)."),
    ] = None,
    mqtt: Annotated[
        str | None, typer.Option("--mqtt", help="MQTT broker, mqtt://HOST:PORT.")
    ] = None,
    scenario: Annotated[
        str | None, typer.Option("--scenario", "-s", help="Default scenario of engagements.")
    ] = None,
    policy: Annotated[
        str | None, typer.Option("--policy", "-p", help="Policy at start (heuristic, brnn, path).")
    ] = None,
    speedup: Annotated[
        str | None,
        typer.Option(
            "--speedup", help="Embedded mock: simulated-time factor, or max (lockstep)."
        ),
    ] = None,
    autostart: Annotated[
        bool, typer.Option("--autostart", help="Start one engagement right away.")
    ] = False,
    record: Annotated[
        Path | None, typer.Option("--record", help="A flight record per engagement in this folder.")
    ] = None,
) -> None:
    """Run the service: REST API, MQTT telemetry, engagements started over REST."""
    import torch

    from swarmctl.api.auth import BindRefused
    from swarmctl.config import ConfigError, load_config

    torch.set_num_threads(1)
    overrides: dict[str, Any] = {
        "api.token": token,
        "mqtt.url": mqtt,
        "engagement.scenario": scenario,
        "engagement.policy": policy,
        "engagement.speedup": _speedup(speedup) if speedup is not None else None,
        "engagement.autostart": True if autostart else None,
        "engagement.record_dir": record,
    }
    if api is not None:
        from swarmctl.api.auth import parse_api_address

        try:
            overrides["api.host"], overrides["api.port"] = parse_api_address(api)
        except ValueError as exc:
            fail(str(exc))
    try:
        settings = load_config(config, **overrides)
    except ConfigError as exc:
        fail(str(exc))
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    err = Console(stderr=True)
    try:
        code = asyncio.run(_serve(settings, err))
    except BindRefused as exc:
        fail(str(exc))
    except OSError as exc:
        fail(str(exc), code=1)
    raise typer.Exit(code)


def _speedup(text: str) -> float | str:
    from swarmctl.commands.engage import _speedup as parse

    return parse(text)


def register(app: typer.Typer) -> None:
    app.command("serve")(serve)
