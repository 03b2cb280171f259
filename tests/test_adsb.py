"""Targets tracked from ADSB_VEHICLE: decoding, the frame, the flags, the mock, a whole flight."""

from __future__ import annotations

import asyncio
import json
import math
import socket
import sys
from pathlib import Path
from typing import Any

import pymap3d
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink2
from typer.testing import CliRunner

from sitl_mock.mavlink import MockSitl
from sitl_mock.mavlink.adsb import ADSB_ICAO_BASE, adsb_vehicle
from sitl_mock.mavlink.errors import SitlConfigError
from swarmcore.clock import ScaledClock
from swarmcore.scenario import load_scenario
from swarmctl.adsb import (
    AdsbTracker,
    decode_adsb_vehicle,
    format_icao,
    mock_icao,
    parse_icao_list,
)
from swarmctl.cli import app
from swarmctl.link import MavLink
from swarmctl.registry import Registry
from swarmctl.telemetry import TelemetryStore

ROOT = Path(__file__).resolve().parents[1]
SC = load_scenario("3v1-fan")
ORIGIN = SC.origin
F = mavlink2
ALL_VALID = (
    F.ADSB_FLAGS_VALID_COORDS
    | F.ADSB_FLAGS_VALID_ALTITUDE
    | F.ADSB_FLAGS_VALID_HEADING
    | F.ADSB_FLAGS_VALID_VELOCITY
    | F.ADSB_FLAGS_VERTICAL_VELOCITY_VALID
)


def _report(
    e_m: float,
    n_m: float,
    u_m: float,
    *,
    icao: int = 0xF00000,
    heading_cdeg: int = 9000,
    speed_cm_s: int = 1500,
    climb_cm_s: int = -250,
    flags: int = ALL_VALID,
    tslc: int = 0,
    alt_type: int = F.ADSB_ALTITUDE_TYPE_GEOMETRIC,
) -> Any:
    """An ADSB_VEHICLE for the point ``e, n, u`` (ENU about the scenario origin), sent
    through pymavlink's encoder and decoder as a receiver's bytes would be."""
    lat, lon, alt = pymap3d.enu2geodetic(
        e_m, n_m, u_m, ORIGIN.lat_deg, ORIGIN.lon_deg, ORIGIN.alt_m
    )
    enc = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    msg = enc.adsb_vehicle_encode(
        icao,
        round(lat * 1e7),
        round(lon * 1e7),
        alt_type,
        round(alt * 1000),
        heading_cdeg,
        speed_cm_s,
        climb_cm_s,
        b"TEST1",
        F.ADSB_EMITTER_TYPE_UAV,
        tslc,
        flags | F.ADSB_FLAGS_VALID_CALLSIGN,
        0,
    )
    parser = mavlink2.MAVLink(None)
    (decoded,) = parser.parse_buffer(bytes(msg.pack(enc)))
    return decoded


def _store() -> TelemetryStore:
    return TelemetryStore(ORIGIN, [1, 2, 3], [101], stale_after_s=1.0)


def test_decode_known_values_and_frame() -> None:
    fix = decode_adsb_vehicle(_report(50.0, 100.0, 120.0), ORIGIN)
    assert fix.icao == 0xF00000 and fix.callsign == "TEST1" and not fix.simulated
    assert fix.pos_enu_m is not None and fix.vel_en_m_s is not None
    # 1e-7 degree and 1 mm quantisation: about a centimetre.
    for got, want in zip(fix.pos_enu_m, (50.0, 100.0, 120.0), strict=True):
        assert got == pytest.approx(want, abs=0.02)
    # Course 90 deg (east), 15 m/s; 2.5 m/s down (ver_velocity is up-positive).
    assert fix.vel_en_m_s == pytest.approx((15.0, 0.0), abs=1e-9)
    assert fix.vel_u_m_s == pytest.approx(-2.5)
    # Course 225 deg (south-west) at 10 m/s: both components negative, 7.07 m/s.
    sw = decode_adsb_vehicle(_report(0, 0, 100, heading_cdeg=22500, speed_cm_s=1000), ORIGIN)
    assert sw.vel_en_m_s == pytest.approx((-10 / math.sqrt(2), -10 / math.sqrt(2)))
    # A known geodetic value, not a round trip: 0.001 deg of latitude north of the
    # origin (47.4 deg N) is 111.2 m on the WGS-84 meridian.
    msg = _report(0, 0, 0)
    msg.lat += 10_000
    north = decode_adsb_vehicle(msg, ORIGIN).pos_enu_m
    assert north is not None and north[1] == pytest.approx(111.2, abs=0.2)
    assert abs(north[0]) < 0.05


def test_mock_builder_round_trips_through_the_decoder() -> None:
    async def main() -> None:
        async with MockSitl(SC, seed=2, gcs=None, adsb=True) as sitl:
            ev = sitl.evaders[0]
            assert ev.snapshot is not None
            msg = adsb_vehicle(ev.snapshot, ADSB_ICAO_BASE, "EVDR1")
            enc = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
            (back,) = mavlink2.MAVLink(None).parse_buffer(bytes(msg.pack(enc)))
            fix = decode_adsb_vehicle(back, ORIGIN)
            assert fix.simulated and fix.callsign == "EVDR1"
            assert fix.pos_enu_m == pytest.approx(ev.snapshot.pos_enu_m, abs=0.05)
            ve, vn, vu = ev.snapshot.vel_enu_m_s
            assert fix.vel_en_m_s == pytest.approx((ve, vn), abs=0.02)
            assert fix.vel_u_m_s == pytest.approx(vu, abs=0.01)

    asyncio.run(main())


def test_invalid_flags_are_ignored_and_absurd_values_rejected() -> None:
    store = _store()
    tr = AdsbTracker(store, {101: 0xF00000})
    # No VALID_COORDS: nothing stored at all.
    assert not tr.handle(_report(10, 10, 100, flags=ALL_VALID & ~F.ADSB_FLAGS_VALID_COORDS), 1.0)
    assert not tr.handle(_report(10, 10, 100, flags=ALL_VALID & ~F.ADSB_FLAGS_VALID_ALTITUDE), 1.0)
    assert tr.stats.no_position == 2 and not store.has_position(101)
    assert tr.missing() == [101]
    # A full report, then one 0.5 s later without heading/velocity/vertical flags: the
    # (wrong) speed fields are ignored, the velocity comes from the displacement.
    assert tr.handle(_report(0, 0, 100, speed_cm_s=1500, climb_cm_s=300), 2.0)
    assert store.vel_enu_m_s[1][0] == pytest.approx((15.0, 0.0, 3.0), abs=1e-6)
    no_vel = F.ADSB_FLAGS_VALID_COORDS | F.ADSB_FLAGS_VALID_ALTITUDE
    assert tr.handle(_report(0, 5, 101, speed_cm_s=9999, climb_cm_s=-999, flags=no_vel), 2.5)
    assert store.vel_enu_m_s[1][0] == pytest.approx((0.0, 10.0, 2.0), abs=0.05)
    assert store.pos_enu_m[1][0] == pytest.approx((0.0, 5.0, 101.0), abs=0.02)
    assert tr.stats.derived_velocity == 1 and tr.missing() == []
    # Dated by tslc: 2 s old data is stored as 2 s old, so it may be stale right away.
    assert tr.handle(_report(0, 6, 101, tslc=0), 3.0)
    assert not tr.handle(_report(0, 7, 101, tslc=2), 4.0)  # older than the stored one
    assert tr.stats.older == 1 and store.pos_enu_m[1][0][1] == pytest.approx(6.0, abs=0.02)
    assert tr.handle(_report(0, 8, 101, tslc=1), 5.0)
    assert store.position_age_s(101, 5.0) == pytest.approx(1.0)
    assert not store.fresh_one(101, 5.5)  # 1.5 s old at 5.5: stale as for telemetry
    # Claimed valid but absurd: rejected, the stored state untouched.
    bad_alt = _report(0, 9, 101, alt_type=7)
    bad_lat = _report(0, 9, 101)
    bad_lat.lat = 91 * 10**7
    bad_hdg = _report(0, 9, 101, heading_cdeg=40000)
    too_fast = _report(0, 9, 101, speed_cm_s=60000)
    too_far = _report(0, 200_000, 101)
    for bad in (bad_alt, bad_lat, bad_hdg, too_fast, too_far):
        assert not tr.handle(bad, 6.0)
    assert tr.stats.rejected == 5
    assert store.pos_enu_m[1][0][1] == pytest.approx(8.0, abs=0.02)
    # Other traffic (an airliner overhead) is counted and ignored.
    assert not tr.handle(_report(0, 0, 3000, icao=0x4840D6), 7.0)
    assert tr.stats.other_traffic == 1


def test_icao_lists_and_tracker_config_errors() -> None:
    assert parse_icao_list("F00000, 0x4840d6") == [0xF00000, 0x4840D6]
    assert format_icao(0x4840D6) == "4840D6" and mock_icao(2) == [0xF00000, 0xF00001]
    for bad, why in (
        ("XYZ", "not a hexadecimal"),
        ("1000000", "24-bit"),
        ("0", "24-bit"),
        ("F00000,f00000", "listed twice"),
        (",", "no ICAO"),
    ):
        with pytest.raises(ValueError, match=why):
            parse_icao_list(bad)
    with pytest.raises(ValueError, match="not targets"):
        AdsbTracker(_store(), {102: 0xF00000})
    with pytest.raises(ValueError, match="two targets"):
        AdsbTracker(TelemetryStore(ORIGIN, [1], [101, 102]), {101: 1, 102: 1})
    with pytest.raises(SitlConfigError, match="adsb_rate_hz"):
        MockSitl(SC, adsb=True, adsb_rate_hz=0.0)


def test_registry_takes_adsb_from_pursuers_and_receivers_only() -> None:
    async def main() -> None:
        store = _store()
        tr = AdsbTracker(store, {101: 0xF00000}, receivers=[200])
        reg = Registry([1, 2, 3], [101], clock=ScaledClock(1.0), telemetry=store, adsb=tr)
        link = MavLink("udpin:127.0.0.1:0")
        addr = ("127.0.0.1", 1)

        def frame(sysid: int, msg: Any) -> Any:
            enc = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=1)
            (out,) = mavlink2.MAVLink(None).parse_buffer(bytes(msg.pack(enc)))
            return out

        hb = mavlink2.MAVLink_heartbeat_message(2, 12, 129, 0, 4, 3)
        adsb = _report(0, 0, 100)
        reg.handle(frame(5, adsb), link, addr)  # a stranger's report: dropped
        reg.handle(frame(1, adsb), link, addr)  # pursuer 1 not bound yet: dropped
        assert tr.stats.reports == 0
        reg.handle(frame(1, hb), link, addr)
        reg.handle(frame(1, adsb), link, addr)  # its onboard receiver
        reg.handle(frame(200, adsb), link, addr)  # the ground receiver
        assert tr.stats.reports == 2 and store.has_position(101)
        # Target 101 is an ICAO address now: a MAVLink system 101 is nobody.
        reg.handle(frame(101, hb), link, addr)
        assert 101 not in reg.vehicles and 101 in reg.stats.unknown_sysid_set
        assert reg.missing() == [2, 3] and reg.tracked_ids() == [1, 101]

    asyncio.run(main())


def test_mock_reports_evaders_only_as_adsb_from_pursuer_one() -> None:
    async def main() -> None:
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
        sock.bind(("127.0.0.1", 0))
        sock.setblocking(False)
        loop = asyncio.get_running_loop()
        parser = mavlink2.MAVLink(None)
        seen: dict[tuple[int, str], int] = {}
        icaos: set[int] = set()
        sc = load_scenario("5v2")

        def take(data: bytes) -> None:
            for m in parser.parse_buffer(data) or ():
                key = (m.get_srcSystem(), m.get_type())
                seen[key] = seen.get(key, 0) + 1
                if m.get_type() == "ADSB_VEHICLE":
                    icaos.add(m.ICAO_address)

        async with MockSitl(
            sc, seed=1, speedup=10.0, gcs=sock.getsockname(), adsb=True, adsb_rate_hz=5.0
        ) as sitl:
            assert sitl.evader_ids == [101, 102]
            while sitl.sim_time_s < 3.0:
                take(await asyncio.wait_for(loop.sock_recv(sock, 65536), 5))
            sim_s = sitl.sim_time_s
            missed = sitl.counters()["missed_stream_slots"]
            sent = [e.streams[F.MAVLINK_MSG_ID_ADSB_VEHICLE].sent for e in sitl.evaders]
        while True:  # what a loaded host left queued in the socket
            try:
                take(sock.recv(65536))
            except BlockingIOError:
                break
        sock.close()
        assert not [k for k in seen if k[0] >= 101]  # no evader speaks MAVLink
        assert icaos == {ADSB_ICAO_BASE, ADSB_ICAO_BASE + 1}
        assert {k[0] for k in seen if k[1] == "ADSB_VEHICLE"} == {1}
        # 5 Hz per evader on the simulated clock (fewer only where a loaded host made the
        # mock drop late stream slots, which it counts); loopback may drop a few in a burst.
        for n in sent:
            assert 5.0 * sim_s - missed - 1 <= n <= 5.0 * sim_s + 1
        assert 0 < seen[(1, "ADSB_VEHICLE")] <= sum(sent)

    asyncio.run(main())


def _quick_scenario(tmp: Path) -> Path:
    """3v1-fan with a wide capture radius: a capture within seconds."""
    text = SC.to_toml().replace("radius_m = 25.0", "radius_m = 150.0")
    text = text.replace('name = "3v1-fan"', 'name = "quick-adsb"')
    path = tmp / "quick-adsb.toml"
    path.write_text(text, encoding="utf-8")
    return path


async def _engage(*args: str) -> tuple[int, str, str]:
    proc = await asyncio.create_subprocess_exec(
        sys.executable,
        "-m",
        "swarmctl.cli",
        "engage",
        *args,
        cwd=ROOT,
        stdout=asyncio.subprocess.PIPE,
        stderr=asyncio.subprocess.PIPE,
    )
    out, err = await asyncio.wait_for(proc.communicate(), 120)
    return proc.returncode or 0, out.decode(), err.decode()


async def test_engage_targets_adsb_flies_to_an_outcome(tmp_path: Path) -> None:
    sc = _quick_scenario(tmp_path)
    rc, out, err = await _engage(
        "--scenario", str(sc), "--targets", "adsb", "--speedup", "max", "--seed", "3", "--json"
    )
    res = json.loads(out)
    assert res["outcome"] == "captured", (res["reason"], res["events"], err)
    assert rc == 0
    assert res["evaders"][0]["id"] == 101 and res["evaders"][0]["captured_at_s"] > 0
    discovered = next(e for e in res["events"] if e["kind"] == "discovered")
    assert "targets by ADS-B: 101=ICAO F00000" in discovered["text"]
    adsb = res["telemetry"]["adsb"]
    assert adsb["used"] > 0 and adsb["rejected"] == 0
    assert 101 not in res["registry"]["unknown_sysids"]  # the evader sent no MAVLink


@pytest.mark.parametrize(
    ("argv", "words"),
    [
        (["--targets", "adsb:XYZ"], "'XYZ' is not a hexadecimal ICAO address"),
        (
            ["--targets", "adsb:F00000,F00001"],
            "--targets adsb: scenario 3v1-fan flies 1 target(s); got 2 ICAO",
        ),
        (
            ["--targets", "adsb", "--connect", "udpin:127.0.0.1:0"],
            "targets' ICAO addresses must be given",
        ),
        (["--targets", "adsbx"], "'adsbx' is not a system id"),
    ],
)
def test_engage_adsb_bad_arguments_are_refused_clearly(argv: list[str], words: str) -> None:
    r = CliRunner().invoke(app, ["engage", "--scenario", "3v1-fan", *argv])
    assert r.exit_code == 2 and words in " ".join(r.output.split()), r.output  # rich wraps


def test_sitl_adsb_rate_is_checked() -> None:
    r = CliRunner().invoke(app, ["sitl", "--adsb", "--adsb-rate-hz", "0"])
    assert r.exit_code == 2 and "adsb_rate_hz" in r.output, r.output
