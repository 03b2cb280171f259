"""``swarmctl sitl``: run the mock SITL fleet of a scenario until Ctrl-C.

Every pursuer and evader becomes its own MAVLink 2 system (pursuers 1..N, evaders
101..) on loopback: all of them on one shared GCS link (QGroundControl style, told
apart by system id) and each pursuer on its own API link, PX4 multi-vehicle style.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import signal
import sys
from typing import TYPE_CHECKING, Annotated

import typer

from swarmctl.commands._common import SCENARIO_HELP, fail, scenario_or_exit
from swarmctl.commands._options import (
    FAULT_FLAGS,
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

if TYPE_CHECKING:
    from sitl_mock.mavlink import MockSitl


def parse_udp_target(url: str) -> tuple[str, int]:
    """``udp://HOST:PORT``, ``udpout:HOST:PORT`` or ``HOST:PORT`` -> ``(host, port)``."""
    text = url.strip()
    for prefix in ("udp://", "udpout://", "udpout:", "udp:"):
        if text.startswith(prefix):
            text = text[len(prefix) :]
            break
    host, sep, port_text = text.rpartition(":")
    if not sep or not host:
        raise ValueError(f"{url!r} is not udp://HOST:PORT")
    try:
        port = int(port_text)
    except ValueError:
        raise ValueError(f"{url!r}: port {port_text!r} is not a number") from None
    if not 1 <= port <= 65535:
        raise ValueError(f"{url!r}: port {port} is outside 1..65535")
    return host, port


def _parse_rates(items: list[str]) -> dict[str, float]:
    """``["ATTITUDE=20", ...]`` -> ``{"ATTITUDE": 20.0}``; names are checked by the mock."""
    out: dict[str, float] = {}
    for item in items:
        name, sep, hz = item.partition("=")
        if not sep or not name:
            raise ValueError(f"{item!r} is not NAME=HZ")
        try:
            out[name.strip().upper()] = float(hz)
        except ValueError:
            raise ValueError(f"{item!r}: {hz!r} is not a number") from None
    return out


def sitl(
    scenario: Annotated[str, typer.Option("--scenario", "-s", help=SCENARIO_HELP)] = "5v2",
    gcs: Annotated[
        str, typer.Option(help="Where the shared link sends (QGroundControl listens on 14550).")
    ] = "udp://127.0.0.1:14550",
    api_base_port: Annotated[
        int,
        typer.Option(help="Pursuer i (system id i+1) sends its own link to this port + i."),
    ] = 14540,
    no_api_ports: Annotated[
        bool, typer.Option("--no-api-ports", help="No per-vehicle links; the shared one only.")
    ] = False,
    speedup: Annotated[float, typer.Option(help="Simulated seconds per wall second.")] = 1.0,
    seed: Annotated[int, typer.Option(help="Seed of the world (deployments, noise).")] = 0,
    autopilot: Annotated[
        str, typer.Option(help="Which autopilot the pursuers emulate: px4 or ardupilot.")
    ] = "px4",
    dynamics: Annotated[
        str,
        typer.Option(
            help="The pursuers' model: pointmass or multirotor (attitude and rate loops, "
            "yaw slew limit, motor lag, drag, gusts; swarmcore.multirotor).",
        ),
    ] = "pointmass",
    v_top: Annotated[
        float | None,
        typer.Option(
            "--v-top",
            help="--dynamics multirotor: top speed at the tilt limit in m/s, set by drag "
            "(default: the scenario's v_max_m_s; stock SITL copters reach 12-15).",
        ),
    ] = None,
    rate: Annotated[
        list[str] | None,
        typer.Option(
            help="A stream rate in simulated Hz, NAME=HZ (e.g. GLOBAL_POSITION_INT=20); "
            "repeatable. Pursuers take any streamable message; evaders change only "
            "the streams they publish (HEARTBEAT, GLOBAL_POSITION_INT, ATTITUDE).",
        ),
    ] = None,
    duration_s: Annotated[
        float, typer.Option(help="Stop after this many simulated seconds (0: until Ctrl-C).")
    ] = 0.0,
    signing_key: SigningKey = None,
    loss: Loss = 0.0,
    latency_ms: LatencyMs = 0.0,
    jitter_ms: JitterMs = 0.0,
    reorder: Reorder = False,
    telemetry_rate_factor: TelemetryRateFactor = 1.0,
    telemetry_rate_from_s: TelemetryRateFromS = 0.0,
    kill_vehicle: KillVehicle = None,
    refuse_modes: RefuseModes = None,
    gps_glitch: GpsGlitch = None,
    fault_seed: FaultSeed = None,
    adsb: Annotated[
        bool,
        typer.Option(
            "--adsb",
            help="Evaders are no MAVLink systems: pursuer 1's ADS-B receiver reports each "
            "as ADSB_VEHICLE (ICAO F00000 + j); track them with engage --targets adsb:...",
        ),
    ] = False,
    adsb_rate_hz: Annotated[
        float, typer.Option(help="ADSB_VEHICLE reports per evader, simulated Hz (--adsb).")
    ] = 2.0,
    grounded: Annotated[
        bool,
        typer.Option(
            "--grounded",
            help="Pursuers start disarmed on the ground below their deployment; they take "
            "MAV_CMD_NAV_TAKEOFF and position setpoints, and the evaders wait until the "
            "first attitude setpoint in OFFBOARD/GUIDED.",
        ),
    ] = False,
) -> None:
    """Run the mock SITL: every vehicle of a scenario as a MAVLink 2 system on loopback."""
    import pydantic
    import torch

    from sitl_mock.mavlink import DEFAULT_EVADER_RATES_HZ, MockSitl, SitlConfigError
    from swarmcore.faults import FaultConfig
    from swarmcore.multirotor import AirframeConfig
    from swarmcore.signing import SigningKeyError, load_key
    from swarmctl.spec import SpecError, problems_of

    # Batch-1 world steps are tiny: worker threads would only add wake-up latency.
    torch.set_num_threads(1)
    sc = scenario_or_exit(scenario)
    try:
        gcs_addr = parse_udp_target(gcs)
    except ValueError as exc:
        fail(f"--gcs: {exc}")
    if not (math.isfinite(speedup) and speedup > 0):
        fail(f"--speedup must be a positive number, got {speedup}")
    if autopilot not in ("px4", "ardupilot"):
        fail(f"--autopilot must be px4 or ardupilot, got {autopilot!r}")
    if dynamics not in ("pointmass", "multirotor"):
        fail(f"--dynamics must be pointmass or multirotor, got {dynamics!r}")
    airframe = None
    if v_top is not None:
        if dynamics != "multirotor":
            fail(f"--v-top {v_top:g}: the multirotor's top speed needs --dynamics multirotor")
        try:
            airframe = AirframeConfig(v_top_m_s=v_top)
        except ValueError as exc:
            fail(f"--v-top: {exc}")
    if not (math.isfinite(duration_s) and duration_s >= 0):
        fail(f"--duration-s must be zero or positive, got {duration_s}")
    try:
        p_rates = _parse_rates(rate or [])
    except ValueError as exc:
        fail(f"--rate: {exc}")
    e_rates = {k: v for k, v in p_rates.items() if k in DEFAULT_EVADER_RATES_HZ}
    key = None
    if signing_key is not None:
        try:
            key = load_key(signing_key)
        except SigningKeyError as exc:
            fail(f"--signing-key: {exc}")
    values = fault_values(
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
    )
    try:
        faults = FaultConfig.model_validate(values)
    except pydantic.ValidationError as exc:
        fail(SpecError(problems_of(exc)).render(FAULT_FLAGS))
    try:
        mock = MockSitl(
            sc,
            seed=seed,
            speedup=speedup,
            gcs=gcs_addr,
            api_base_port=None if no_api_ports else api_base_port,
            autopilot=autopilot,  # type: ignore[arg-type]
            pursuer_rates_hz=p_rates,
            evader_rates_hz=e_rates,
            signing_key=key,
            faults=faults,
            adsb=adsb,
            adsb_rate_hz=adsb_rate_hz,
            grounded=grounded,
            dynamics=dynamics,  # type: ignore[arg-type]
            airframe=airframe,
        )
    except SitlConfigError as exc:
        fail(str(exc))
    try:
        asyncio.run(_serve(mock, duration_s))
    except SitlConfigError as exc:
        fail(str(exc))


async def _serve(mock: MockSitl, duration_s: float) -> None:
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        with contextlib.suppress(NotImplementedError, RuntimeError):
            loop.add_signal_handler(sig, stop.set)
    async with mock as s:
        sc = s.scenario
        print(
            f"mock SITL {sc.label}: {sc.n_pursuers} pursuers (sysid "
            f"{s.pursuer_ids[0]}..{s.pursuer_ids[-1]}, {s.profile.name}), {sc.n_evaders} evaders "
            f"(sysid {s.evader_ids[0]}..{s.evader_ids[-1]}), speedup {s.clock.speedup:g}",
            flush=True,
        )
        if s.dynamics is not None:
            v_top = s.dynamics.v_top_m_s
            print(f"multirotor pursuers: top speed {v_top:g} m/s at the tilt limit", flush=True)
        if s.signing is not None:
            print(f"MAVLink 2 signing on (link id {s.signing.link_id})", flush=True)
        if s.grounded:
            print(
                "grounded: pursuers disarmed on the floor below their deployment; the "
                "evaders wait for the first OFFBOARD/GUIDED attitude setpoint",
                flush=True,
            )
        if s.adsb:
            icao = ",".join(f"{e.icao:06X}" for e in s.evaders)  # type: ignore[attr-defined]
            print(
                f"evaders by ADS-B only: ADSB_VEHICLE from system id {s.pursuer_ids[0]}, "
                f"ICAO {icao} (engage --connect ... --targets adsb:{icao})",
                flush=True,
            )
        if s.faults is not None:
            active = s.fault_config.model_dump(exclude_defaults=True)
            print(f"faults: {active}", flush=True)
        gcs_to = f"{s.gcs[0]}:{s.gcs[1]}" if s.gcs else "(peers only)"
        print(f"shared link: 127.0.0.1:{s.gcs_local_port} -> {gcs_to}", flush=True)
        for sid, port in s.api_local_ports.items():
            print(
                f"pursuer {sid}: 127.0.0.1:{port} -> 127.0.0.1:{s.api_target_ports[sid]}",
                flush=True,
            )
        tty = sys.stdout.isatty()
        while not stop.is_set():
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(stop.wait(), timeout=1.0)
            st = s.status()
            c = s.counters()
            modes = " ".join(f"{k}:{v}" for k, v in st["pursuers"].items())
            bad = c["garbage"] + c["bad_crc"] + c["unknown_msgid"] + c["truncated"]
            line = (
                f"t={st['sim_time_s']:.1f}s world={st['world_time_s']:.1f}s {st['outcome']} "
                f"rx={st['rx']} tx={st['tx']} bad={bad} lag={st['lag_s']:.2f}s | {modes}"
            )
            if c["signing"] is not None:
                refused = c["unsigned"] + c["bad_signature"] + c["replayed"]
                line += f" | signing refused {refused}"
            if c["faults"] is not None:
                f = c["faults"]
                line += f" | lost {f['lost_rx'] + f['lost_tx']} dead {f['dead_rx'] + f['dead_tx']}"
            print(("\r" + line + "\x1b[K") if tty else line, end="" if tty else "\n", flush=True)
            if duration_s and s.sim_time_s >= duration_s:
                break
    print("\nmock SITL stopped" if tty else "mock SITL stopped", flush=True)


def register(app: typer.Typer) -> None:
    app.command("sitl")(sitl)
