"""Streams on request, the EKF's cold boot and the 2025 parameter names, as the real
autopilots do them (``MockSitl(streams="on-request", ekf_boot_s=...)``).

Rates are measured on the mock's simulated clock (``time_boot_ms`` of the messages),
never on the wall clock; every wait is a condition (a number of messages), not a sleep.
The rate tests run the mock at real time (``RATE_SPEEDUP``): a loaded host then still
sends every message on its slot (at speedup 5 a starved process sends late ones). They
also let the mock catch up after any stall (``no_stream_drops``): by default it drops the
slots of a stall longer than half a second, and on a host loaded enough to stall it that
long the measured rate would then be the host's, not the one requested.
"""

from __future__ import annotations

import time
from typing import Any

import pytest
from conftest import open_fleet
from sitl_helpers import Gcs

from sitl_mock.mavlink import MockSitl, SitlConfigError
from sitl_mock.mavlink import sitl as sitl_module
from sitl_mock.mavlink.dialect import mavlink
from swarmcore import load_scenario

INTERVAL = mavlink.MAV_CMD_SET_MESSAGE_INTERVAL
GPI = mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT
ATT = mavlink.MAVLINK_MSG_ID_ATTITUDE
EKF = mavlink.MAVLINK_MSG_ID_EKF_STATUS_REPORT
EKF_POS = mavlink.EKF_POS_HORIZ_ABS
RATE_SPEEDUP = 1.0
STOCK = {"autopilot": "ardupilot", "streams": "on-request", "ekf_boot_s": 0.0}


@pytest.fixture
def no_stream_drops(monkeypatch: pytest.MonkeyPatch) -> None:
    """Every slot is sent, late if the host stalled the mock (none dropped)."""
    monkeypatch.setattr(sitl_module, "STREAM_CATCHUP_S", 3600.0)


async def gather(gcs: Gcs, sysid: int, kind: str, n: int, timeout_s: float = 30.0) -> list[Any]:
    """Every message from ``sysid`` until ``n`` of type ``kind`` have arrived."""
    out: list[Any] = []
    deadline = time.monotonic() + timeout_s
    while sum(m.get_type() == kind for m in out) < n:
        left = deadline - time.monotonic()
        out.append(await gcs.recv_until(lambda m: m.get_srcSystem() == sysid, max(left, 0.01)))
    return out


def mean_gap_ms(msgs: list[Any], kind: str) -> float:
    """The mean interval over the whole run, in simulated ms: a message the loaded host
    sent late, then caught up on, does not move it (per-gap medians would)."""
    stamps = [m.time_boot_ms for m in msgs if m.get_type() == kind]
    return (stamps[-1] - stamps[0]) / (len(stamps) - 1)


async def read_param(gcs: Gcs, sysid: int, name: str) -> Any:
    gcs.mav.param_request_read_send(sysid, 1, name.encode(), -1)
    return await gcs.recv_until(
        lambda m: (
            m.get_type() == "PARAM_VALUE" and m.get_srcSystem() == sysid and m.param_id == name
        )
    )


@pytest.mark.usefixtures("no_stream_drops")
async def test_ardupilot_sends_only_heartbeats_until_asked_then_the_requested_rate() -> None:
    async with open_fleet(speedup=RATE_SPEEDUP, **STOCK) as (_, gcs):
        quiet = await gather(gcs, 2, "HEARTBEAT", 3)  # two seconds of simulated time
        assert {m.get_type() for m in quiet} == {"HEARTBEAT"}
        assert await gcs.command(2, INTERVAL, ATT, 50_000) == mavlink.MAV_RESULT_ACCEPTED
        got = await gather(gcs, 2, "ATTITUDE", 41)
        assert mean_gap_ms(got[1:], "ATTITUDE") == pytest.approx(50, rel=0.1)  # 20 Hz simulated
        assert "GLOBAL_POSITION_INT" not in {m.get_type() for m in got}  # not asked for
        # -1 stops it; 0 is the default rate, and a stock Copter streams nothing by default.
        assert await gcs.command(2, INTERVAL, ATT, -1) == mavlink.MAV_RESULT_ACCEPTED
        assert await gcs.command(2, INTERVAL, GPI, 0) == mavlink.MAV_RESULT_ACCEPTED
        gcs.mav.command_long_send(
            2, 1, mavlink.MAV_CMD_GET_MESSAGE_INTERVAL, 0, ATT, 0, 0, 0, 0, 0, 0
        )
        iv = await gcs.recv_until(lambda m: m.get_type() == "MESSAGE_INTERVAL")
        assert iv.interval_us == -1
        after = await gather(gcs, 2, "HEARTBEAT", 3)
        first = next(i for i, m in enumerate(after) if m.get_type() == "HEARTBEAT")
        assert {m.get_type() for m in after[first:]} == {"HEARTBEAT"}  # (one in flight)


@pytest.mark.usefixtures("no_stream_drops")
async def test_request_data_stream_sets_a_group_and_its_mavn_rate() -> None:
    async with open_fleet(speedup=RATE_SPEEDUP, **STOCK) as (sitl, gcs):
        gcs.mav.request_data_stream_send(1, 1, mavlink.MAV_DATA_STREAM_POSITION, 4, 1)
        got = await gather(gcs, 1, "GLOBAL_POSITION_INT", 9)
        assert mean_gap_ms(got, "GLOBAL_POSITION_INT") == pytest.approx(250, rel=0.1)
        assert mean_gap_ms(got, "LOCAL_POSITION_NED") == pytest.approx(250, rel=0.1)
        assert (await read_param(gcs, 1, "MAV1_POSITION")).param_value == 4.0
        assert (await read_param(gcs, 1, "MAV1_EXTRA1")).param_value == 0.0
        gcs.mav.request_data_stream_send(1, 1, mavlink.MAV_DATA_STREAM_POSITION, 4, 0)  # stop
        assert (await read_param(gcs, 1, "MAV1_POSITION")).param_value == 0.0
        assert sitl.vehicle(1).streams[GPI].period_s is None


@pytest.mark.usefixtures("no_stream_drops")
async def test_px4_streams_unasked_and_honours_set_message_interval() -> None:
    async with open_fleet(speedup=RATE_SPEEDUP, autopilot="px4") as (_, gcs):
        got = await gather(gcs, 1, "GLOBAL_POSITION_INT", 12)
        assert {"ATTITUDE", "GLOBAL_POSITION_INT", "SYS_STATUS"} <= {m.get_type() for m in got}
        assert await gcs.command(1, INTERVAL, ATT, 40_000) == mavlink.MAV_RESULT_ACCEPTED
        got = await gather(gcs, 1, "ATTITUDE", 61)
        assert mean_gap_ms(got[20:], "ATTITUDE") == pytest.approx(40, rel=0.1)


async def test_no_position_before_the_ekf_is_ready_and_no_arming() -> None:
    boot_s = 6.0
    async with open_fleet(
        autopilot="ardupilot", streams="on-request", ekf_boot_s=boot_s, grounded=True
    ) as (sitl, gcs):
        assert await gcs.command(1, INTERVAL, GPI, 100_000) == mavlink.MAV_RESULT_ACCEPTED
        assert await gcs.command(1, INTERVAL, EKF, 500_000) == mavlink.MAV_RESULT_ACCEPTED
        arm = mavlink.MAV_CMD_COMPONENT_ARM_DISARM
        before = await gather(gcs, 1, "EKF_STATUS_REPORT", 2)
        assert "GLOBAL_POSITION_INT" not in {m.get_type() for m in before}
        assert all(not m.flags & EKF_POS for m in before if m.get_type() == "EKF_STATUS_REPORT")
        if sitl.sim_time_s < boot_s - 1.0:  # (a stalled host may have slept through it)
            assert await gcs.command(1, arm, 1) == mavlink.MAV_RESULT_FAILED
            assert not sitl.vehicle(1).armed
        first = await gcs.recv_until(
            lambda m: m.get_type() == "GLOBAL_POSITION_INT" and m.get_srcSystem() == 1, 30.0
        )
        assert first.time_boot_ms >= boot_s * 1000
        report = await gcs.recv_until(
            lambda m: m.get_type() == "EKF_STATUS_REPORT" and m.get_srcSystem() == 1
        )
        assert report.flags & EKF_POS and report.flags & mavlink.EKF_PRED_POS_HORIZ_ABS
        assert await gcs.command(1, arm, 1) == mavlink.MAV_RESULT_ACCEPTED


async def test_each_autopilot_reports_its_own_estimator_message() -> None:
    """PX4 streams ESTIMATOR_STATUS unasked (1 Hz, an onboard link) with EKF2's flags:
    constant-position mode while at rest on the ground, as a stock PX4 reports 0x03ff, and
    not in flight; it has no EKF_STATUS_REPORT (FAILED). ArduPilot has no
    ESTIMATOR_STATUS (DENIED)."""
    est = mavlink.MAVLINK_MSG_ID_ESTIMATOR_STATUS
    const_pos = mavlink.ESTIMATOR_CONST_POS_MODE
    async with open_fleet(speedup=RATE_SPEEDUP, autopilot="px4", grounded=True) as (sitl, gcs):
        grounded = await gcs.recv_until(
            lambda m: m.get_type() == "ESTIMATOR_STATUS" and m.get_srcSystem() == 1, 30.0
        )
        assert grounded.flags == 0x03FF  # what PX4 SIH reported at rest
        assert await gcs.command(1, INTERVAL, EKF, 500_000) == mavlink.MAV_RESULT_FAILED
        assert await gcs.command(1, INTERVAL, est, 200_000) == mavlink.MAV_RESULT_ACCEPTED
    async with open_fleet(speedup=RATE_SPEEDUP, autopilot="px4") as (sitl, gcs):  # in flight
        flying = await gcs.recv_until(
            lambda m: m.get_type() == "ESTIMATOR_STATUS" and m.get_srcSystem() == 1, 30.0
        )
        assert not flying.flags & const_pos
        assert flying.flags & mavlink.ESTIMATOR_PRED_POS_HORIZ_ABS
    async with open_fleet(**STOCK) as (sitl, gcs):
        assert await gcs.command(2, INTERVAL, est, 500_000) == mavlink.MAV_RESULT_DENIED
        assert await gcs.command(2, INTERVAL, EKF, 500_000) == mavlink.MAV_RESULT_ACCEPTED
        assert est not in sitl.vehicle(2).streams


async def test_parameters_under_their_2025_names() -> None:
    async with open_fleet(**STOCK) as (sitl, gcs):
        pursuer = sitl.scenario.pursuer
        assert (await read_param(gcs, 2, "MAV_SYSID")).param_value == 2.0
        angle = await read_param(gcs, 2, "ATC_ANGLE_MAX")
        assert angle.param_value == pytest.approx(pursuer.tilt_max_deg)
        assert angle.param_type == mavlink.MAV_PARAM_TYPE_REAL32
        boost = await read_param(gcs, 2, "ATC_ANGLE_BOOST")
        assert boost.param_value == 1.0 and boost.param_type == mavlink.MAV_PARAM_TYPE_INT8
        hover = await read_param(gcs, 2, "MOT_THST_HOVER")
        assert hover.param_value == pytest.approx(pursuer.hover_thrust)
        assert (await read_param(gcs, 2, "MOT_THST_EXPO")).param_value == pytest.approx(0.65)
        for name in ("MAV1_RAW_SENS", "MAV1_EXT_STAT", "MAV1_EXTRA3", "MAV_GCS_SYSID"):
            assert (await read_param(gcs, 2, name)).param_id == name
        # The pre-2025 names are gone: nothing answers them.
        for old in ("SYSID_THISMAV", "SR0_POSITION", "ANGLE_MAX"):
            gcs.mav.param_request_read_send(2, 1, old.encode(), -1)
        await read_param(gcs, 2, "MAV_SYSID")  # answered after all three
        assert sitl.vehicle(2).counters.unhandled["PARAM_REQUEST_READ(unknown)"] == 3
    async with open_fleet(autopilot="px4") as (sitl, gcs):
        tilt = await read_param(gcs, 1, "MPC_TILTMAX_AIR")
        assert tilt.param_value == pytest.approx(sitl.scenario.pursuer.tilt_max_deg)
        hover = await read_param(gcs, 1, "MPC_THR_HOVER")
        assert hover.param_value == pytest.approx(sitl.scenario.pursuer.hover_thrust)


def test_boot_defaults_and_bad_options() -> None:
    sc = load_scenario("3v1-fan")
    stock = MockSitl(sc, autopilot="ardupilot", streams="on-request", gcs=None)
    assert all(p.ekf_boot_s == 40.0 for p in stock.pursuers)  # a cold ArduCopter
    assert MockSitl(sc, autopilot="ardupilot", gcs=None).pursuers[0].ekf_boot_s == 0.0
    # By default each profile streams as its stock autopilot: ArduPilot only on request.
    ardu = MockSitl(sc, autopilot="ardupilot", gcs=None).pursuers[0].streams
    assert all(st.period_s is None for mid, st in ardu.items() if mid != 0)
    px4 = MockSitl(sc, autopilot="px4", gcs=None).pursuers[0].streams
    assert px4[mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT].period_s is not None
    assert MockSitl(sc, autopilot="px4", streams="on-request", gcs=None).pursuers[0].ekf_boot_s == 0
    with pytest.raises(SitlConfigError, match="streams"):
        MockSitl(sc, streams="sometimes", gcs=None)  # type: ignore[arg-type]
    with pytest.raises(SitlConfigError, match="ekf_boot_s"):
        MockSitl(sc, ekf_boot_s=-1.0, gcs=None)
    with pytest.raises(SitlConfigError, match="ekf_boot_s"):
        MockSitl(sc, ekf_boot_s=float("nan"), gcs=None)
