"""``swarmctl engage``: fly one engagement with a policy over MAVLink.

With no ``--connect`` it starts the bundled mock SITL on free loopback ports and flies
against it; with ``--connect URL ...`` it flies whatever answers there, and arms or
switches modes only with ``--live``.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import math
from collections import deque
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.console import Console, Group
from rich.live import Live
from rich.table import Table

from swarmctl.commands._common import SCENARIO_HELP, fail
from swarmctl.commands._options import (
    FAULT_FLAGS,
    SAFETY_FLAGS,
    FaultSeed,
    GpsGlitch,
    JitterMs,
    KillVehicle,
    LatencyMs,
    Loss,
    RefuseModes,
    Reorder,
    SigningKey,
    TelemetryRateFactor,
    TelemetryRateFromS,
    fault_values,
)

log = logging.getLogger(__name__)


def _adsb_targets(text: str | None) -> tuple[bool, list[int] | None]:
    """``--targets adsb`` -> (True, None: the embedded mock's ICAO addresses);
    ``adsb:F00000,4840D6`` -> (True, those, in target order); else (False, None)."""
    t = (text or "").strip()
    if t.lower() == "adsb":
        return True, None
    if t.lower().startswith("adsb:"):
        from swarmctl.adsb import parse_icao_list

        return True, parse_icao_list(t[5:], "--targets adsb:")
    return False, None


class _View:
    """The live table: per pursuer target, distance, mode and link age; recent events."""

    def __init__(self) -> None:
        self.events: deque[str] = deque(maxlen=8)
        self.bridge: Any = None

    def on_event(self, ev: Any) -> None:
        who = f" {ev.sysid}" if ev.sysid is not None else ""
        self.events.append(f"[dim]{ev.t_s:6.1f}s[/] {ev.kind}{who}: {ev.text}")

    def render(self) -> Group:
        table = Table(title="pursuers", expand=False)
        for col in ("id", "target", "distance m", "mode", "link age s", "team"):
            table.add_column(col, justify="right" if col != "mode" else "left")
        b = self.bridge
        if b is not None:
            tel, reg, ctl = b.telemetry, b.registry, b.controller
            now = b.clock.now()
            e_pos = tel.pos_enu_m[1]
            for i, sysid in enumerate(b.pursuer_ids):
                v = reg.vehicles.get(sysid)
                target, dist = "-", math.inf
                for j, tid in enumerate(b.target_ids):
                    if ctl.e_active[j]:
                        d = float(((tel.pos_enu_m[0][i] - e_pos[j]) ** 2).sum() ** 0.5)
                        if d < dist:
                            target, dist = str(tid), d
                age = tel.position_age_s(sysid, now)
                table.add_row(
                    str(sysid),
                    target,
                    f"{dist:.0f}" if math.isfinite(dist) else "-",
                    v.mode_name if v else "(not seen)",
                    f"{age:.1f}" if math.isfinite(age) else "-",
                    "released" if v and v.released else ("yes" if ctl.team_mask[i] else "no"),
                )
        return Group(table, *self.events)


async def _fly(
    plan: Any, policy: Any, view: _View | None, recorder: Any, cp: Any
) -> Any:
    """Fly ``plan`` with the live view and the control plane (``--api``/``--mqtt``)
    hooked to it."""
    from swarmctl.api.engage_hook import fly_tracked
    from swarmctl.flight import fly

    on_event = view.on_event if view else None
    if cp is not None:
        on_event = cp.chain_event(on_event)
    live_ctx: Any = contextlib.nullcontext()
    refresher: asyncio.Task[None] | None = None

    async def refresh(live: Live) -> None:
        while True:
            live.update(view.render())  # type: ignore[union-attr]
            await asyncio.sleep(0.25)

    def start(bridge: Any, _sitl: Any = None) -> None:
        nonlocal refresher
        if view is not None:
            view.bridge = bridge
            refresher = asyncio.create_task(refresh(live_ctx))

    if cp is not None:
        start = cp.chain_start(start)
    if view is not None:
        live_ctx = Live(view.render(), console=Console(stderr=True), refresh_per_second=4)
    with live_ctx:
        try:
            return await fly_tracked(
                cp, fly(plan, policy, recorder=recorder, on_event=on_event, on_start=start)
            )
        finally:
            if refresher is not None:
                refresher.cancel()
                live_ctx.update(view.render())  # type: ignore[union-attr]  # the final state


#: EngagementSpec field -> the flag that sets it (every refusal names what was typed)
FLAGS = {
    "scenario": "--scenario",
    "policy": "--policy",
    "seed": "--seed",
    "speedup": "--speedup",
    "rate_hz": "--rate",
    "record_dir": "--record",
    "vehicles.connect": "--connect",
    "vehicles.live": "--live",
    "vehicles.pursuers": "--pursuers",
    "vehicles.targets": "--targets",
    "vehicles.adsb": "--targets adsb",
    "vehicles.adsb_icao": "--targets adsb",
    "vehicles.takeoff": "--takeoff",
    "vehicles.grounded": "--grounded",
    "vehicles.deploy_tolerance_m": "--deploy-tolerance",
    "vehicles.autopilot": "--autopilot",
    "vehicles.dynamics": "--dynamics",
    "vehicles.v_top_m_s": "--v-top",
    "vehicles.drag_ff": "--drag-ff",
    "vehicles.signing_key_file": "--signing-key",
    "vehicles.forward": "--forward",
    **{f"safety.{k}": v for k, v in SAFETY_FLAGS.items()},
    **{f"faults.{k}": v for k, v in FAULT_FLAGS.items()},
}


def engage(
    scenario: str = typer.Option("5v2", "--scenario", "-s", help=SCENARIO_HELP),
    policy: str = typer.Option(
        None,
        "--policy",
        "-p",
        help="heuristic, intercept, course, brnn, maddpg or a .safetensors checkpoint "
        "(default: brnn when shipped for the scenario, else heuristic).",
    ),
    connect: Annotated[
        list[str] | None,
        typer.Option(
            "--connect",
            "-c",
            help="MAVLink URL (udpin:HOST:PORT, udpout:HOST:PORT, tcp:HOST:PORT); repeat for "
            "one link per vehicle. Default: start the embedded mock SITL on loopback.",
        ),
    ] = None,
    speedup: str = typer.Option(
        "1",
        "--speedup",
        help="Embedded mock only: simulated seconds per wall second (0 < X <= 1000), or "
        "max: mock and bridge in lockstep on a virtual clock, as fast as the host allows, "
        "the same engagement for the same --seed.",
    ),
    rate: float = typer.Option(None, "--rate", help="Control rate in Hz (default: 1/dt_s)."),
    seed: int = typer.Option(0, "--seed", help="Mock SITL deployment seed."),
    record: Annotated[
        Path | None,
        typer.Option("--record", help="Write engagement.tlog, result.json, trajectory.png here."),
    ] = None,
    as_json: bool = typer.Option(False, "--json", help="Print the result as one JSON object."),
    live: bool = typer.Option(
        False, "--live", help="Allow arming and mode changes of real vehicles."
    ),
    pursuers: str = typer.Option(None, "--pursuers", help="Pursuer system ids, e.g. 2,3,4."),
    targets: str = typer.Option(
        None,
        "--targets",
        help="Target system ids, e.g. 101; or adsb[:ICAO,...]: track the targets from "
        "ADSB_VEHICLE (hex ICAO addresses in target order; bare adsb: the embedded mock's).",
    ),
    takeoff: bool = typer.Option(
        False,
        "--takeoff",
        help="Arm, take off and fly grounded pursuers to their deployment (the scenario's "
        "draw for --seed) before engaging; real vehicles need --live too. With the "
        "embedded mock it implies --grounded.",
    ),
    grounded: bool = typer.Option(
        False,
        "--grounded",
        help="Embedded mock only: its pursuers start disarmed on the ground below their "
        "deployment (without --takeoff the engagement waits for them, then times out).",
    ),
    autopilot: str = typer.Option(
        "px4",
        "--autopilot",
        help="Embedded mock only: the autopilot its vehicles behave as (px4 or ardupilot).",
    ),
    dynamics: str = typer.Option(
        "pointmass",
        "--dynamics",
        help="Embedded mock only: its pursuers fly the point mass or a multirotor "
        "(attitude and rate loops, yaw slew limit, motor lag, drag, gusts).",
    ),
    v_top: float = typer.Option(
        None,
        "--v-top",
        help="--dynamics multirotor: top speed at the tilt limit in m/s, set by drag "
        "(default: the scenario's v_max_m_s; stock SITL copters reach 12-15).",
    ),
    drag_ff: bool | None = typer.Option(
        None,
        "--drag-ff/--no-drag-ff",
        help="Add the drag each pursuer meets (fitted online from its telemetry) to the "
        "learned policy's thrust: on an airframe with drag it flies what the point-mass "
        "policy means. Default: on against real vehicles (--connect) and --dynamics "
        "multirotor, off on the point-mass mock (no drag to find). The rule-based pursuer "
        "(heuristic) cancels drag itself and flies as it is.",
        show_default=False,
    ),
    deploy_tolerance: float = typer.Option(
        5.0,
        "--deploy-tolerance",
        help="--takeoff: metres from its deployment point that count as there.",
    ),
    forward: Annotated[
        list[str] | None,
        typer.Option(
            "--forward",
            help="udp:HOST:PORT of another ground station (QGroundControl, MAVProxy) that "
            "gets every vehicle's MAVLink and may send to them; repeatable. A mode change "
            "it sends counts as a pilot taking over.",
        ),
    ] = None,
    api: str = typer.Option(None, "--api", help="Serve the REST API on HOST:PORT (hot swap)."),
    token: str = typer.Option(None, "--token", help="API bearer token (or SWARMCTL_TOKEN)."),
    mqtt: str = typer.Option(None, "--mqtt", help="Publish telemetry to mqtt://HOST:PORT."),
    signing_key: SigningKey = None,
    loss: Loss = 0.0,
    latency_ms: LatencyMs = 0.0,
    jitter_ms: JitterMs = 0.0,
    kill_vehicle: KillVehicle = None,
    reorder: Reorder = False,
    telemetry_rate_factor: TelemetryRateFactor = 1.0,
    telemetry_rate_from_s: TelemetryRateFromS = 0.0,
    refuse_modes: RefuseModes = None,
    gps_glitch: GpsGlitch = None,
    fault_seed: FaultSeed = None,
    fence_margin_m: float = typer.Option(
        None, "--fence-margin-m", help="Safety: geofence this far inside the arena wall (20)."
    ),
    vertical_margin_m: float = typer.Option(
        None, "--vertical-margin-m", help="Safety: and above floor / below ceiling (2)."
    ),
    separation_m: float = typer.Option(
        None, "--separation-m", help="Safety: closest two pursuers may come, m (8; 0: off)."
    ),
    no_safety: bool = typer.Option(
        False, "--no-safety", help="DANGER: no geofence, no separation (warned loudly)."
    ),
) -> None:
    """Fly one engagement: the policy at the control rate, SET_ATTITUDE_TARGET over MAVLink.

    Every option lands in one EngagementSpec (swarmctl/spec.py), the model that
    swarmctl.toml and POST /engagements build too; a refusal names the flag.
    """
    import torch

    from policy.registry import PolicySpecError, resolve_policy
    from swarmctl.errors import LinkError
    from swarmctl.record import TlogWriter, write_record
    from swarmctl.registry import parse_id_list
    from swarmctl.spec import EngagementSpec, SpecError, default_policy

    torch.set_num_threads(1)  # one small batch per tick: threads only add jitter
    err = Console(stderr=True)
    margins = (fence_margin_m, vertical_margin_m, separation_m)
    if no_safety and any(v is not None for v in margins):
        fail("--no-safety turns the safety layer off: its margins cannot be set with it")
    try:
        p_ids = parse_id_list(pursuers, "--pursuers") if pursuers else None
        adsb, adsb_icao = _adsb_targets(targets)
        t_ids = parse_id_list(targets, "--targets") if targets and not adsb else None
    except ValueError as exc:
        fail(str(exc))
    given: dict[str, Any] = {
        "scenario": scenario,
        "policy": policy,
        "seed": seed,
        "speedup": _speedup(speedup),
        "rate_hz": rate,
        "record_dir": record,
        "vehicles": {
            "connect": connect or [],
            "live": live,
            "pursuers": p_ids,
            "targets": t_ids,
            "adsb": adsb,
            "adsb_icao": adsb_icao,
            "takeoff": takeoff,
            "grounded": grounded,
            "deploy_tolerance_m": deploy_tolerance,
            "autopilot": autopilot,
            "dynamics": dynamics,
            "v_top_m_s": v_top,
            "drag_ff": drag_ff,
            "signing_key_file": signing_key,
            "forward": forward or [],
        },
        "safety": {
            "enabled": not no_safety,
            "fence_margin_m": fence_margin_m,
            "vertical_margin_m": vertical_margin_m,
            "min_separation_m": separation_m,
        },
        "faults": fault_values(
            loss=loss,
            latency_ms=latency_ms,
            jitter_ms=jitter_ms,
            reorder=reorder,
            telemetry_rate_factor=telemetry_rate_factor,
            telemetry_rate_from_s=telemetry_rate_from_s,
            kill_vehicle=kill_vehicle,
            refuse_modes=refuse_modes,
            gps_glitch=gps_glitch,
            fault_seed=fault_seed,
        ),
    }
    try:
        plan = EngagementSpec.build(_given(given)).resolve()
    except SpecError as exc:
        fail(exc.render(FLAGS))
    sc, spec = plan.scenario, plan.spec
    if no_safety:
        err.print(
            "[bold red]WARNING: --no-safety: the safety layer is OFF. No geofence, no "
            "pursuer separation: the policy's commands go to the "
            f"{'REAL VEHICLES' if connect else 'vehicles'} unchanged.[/]"
        )
    from swarmctl.api.engage_hook import check_options

    try:
        cp_opts = check_options(api, token, mqtt)
    except ValueError as exc:
        fail(str(exc))
    if policy is None:
        err.print(f"policy: {plan.policy} ({default_policy(sc.name)[1]})")
    try:
        pol = resolve_policy(plan.policy, sc)
    except PolicySpecError as exc:
        fail(str(exc))
    if connect and not live:
        err.print(
            "[yellow]--connect without --live:[/] the bridge will discover the vehicles and "
            "check their telemetry, but refuses to arm or switch modes of real vehicles."
        )
    tlog = None
    if spec.record_dir is not None:
        spec.record_dir.mkdir(parents=True, exist_ok=True)
        tlog = TlogWriter(spec.record_dir / "engagement.tlog")
    view = None if as_json or not err.is_terminal else _View()
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    try:
        from swarmctl.api.engage_hook import with_control_plane

        def flight(cp: Any) -> Any:
            return _fly(plan, pol, view, tlog, cp)

        result = asyncio.run(with_control_plane(cp_opts, sc, pol, plan.policy, flight))
    except LinkError as exc:
        fail(str(exc))
    finally:
        if tlog is not None:
            tlog.close()
    paths = (
        write_record(spec.record_dir, result, plan.pursuer_ids, plan.target_ids)
        if spec.record_dir is not None
        else {}
    )
    if as_json:
        print(json.dumps(result.as_dict() | ({"record": paths} if paths else {})))
    else:
        _summary(result, paths)
    raise typer.Exit(0 if result.outcome != "aborted" else 1)


def _speedup(text: str) -> float | str:
    """``--speedup``: a number, or ``max`` (the spec checks the range)."""
    if text.strip().lower() == "max":
        return "max"
    try:
        return float(text)
    except ValueError:
        fail(f"--speedup: expected a number of simulated seconds per second or max, got {text!r}")


def _given(values: dict[str, Any]) -> dict[str, Any]:
    """The options the user set: None (an option left out) keeps the spec's default."""
    return {
        k: _given(v) if isinstance(v, dict) else v
        for k, v in values.items()
        if v is not None
    }


def _summary(result: Any, paths: dict[str, str]) -> None:
    out = Console()
    lp = result.loop
    out.print(
        f"[bold]{result.scenario}[/] with [bold]{result.policy}[/]: "
        f"[bold]{result.outcome}[/] ({result.reason}) after {result.duration_s:.1f} s"
    )
    for e in result.evaders:
        t = e["captured_at_s"]
        out.print(
            f"  evader {e['id']}: "
            + (f"captured at {t:.1f} s" if t is not None else "not captured")
        )
    out.print(
        f"  loop: {lp.get('ticks', 0)} ticks at {lp.get('rate_hz', 0):.1f} Hz, latency p50 "
        f"{lp.get('latency_ms_p50')} ms, p99 {lp.get('latency_ms_p99')} ms, "
        f"{lp.get('deadline_misses', 0)} deadline misses"
    )
    if lp.get("drag_ff"):
        out.print("  drag compensation: on (the drag fitted per pursuer added to the thrust)")
    sf = lp.get("safety") or {}
    cfg = sf.get("settings") or {}
    if cfg:
        out.print(
            f"  safety: fence {cfg['fence_margin_m']:g} m inside the wall, separation "
            f"{cfg['min_separation_m']:g} m: {sf.get('geofence_corrections', 0)} geofence and "
            f"{sf.get('separation_corrections', 0)} separation corrections"
            if cfg.get("enabled")
            else "  safety: [bold red]OFF[/] (--no-safety)"
        )
    if result.released:
        out.print(f"  released (pilot took over, or lost): {result.released}")
    out.print(f"  held at the end: {result.held}")
    for name, path in paths.items():
        out.print(f"  {name}: {path}")


def register(app: typer.Typer) -> None:
    app.command("engage")(engage)
