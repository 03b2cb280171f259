"""The multirotor model (``swarmcore.multirotor``) and the mock flying it.

Behavioural: a commanded attitude moves the vehicle the right way; drag sets the top speed
at the tilt limit; yaw slews at its limit while the tilt is tracked; a seed fixes a run.
"""

from __future__ import annotations

import asyncio
import itertools
import math

import pytest
import torch
from conftest import open_fleet
from sitl_helpers import q_from_euler_ned, stream_attitude

from sitl_mock.mavlink import MockSitl, SitlConfigError
from sitl_mock.mavlink.dialect import mavlink
from swarmcore import load_scenario
from swarmcore.clock import VirtualClock
from swarmcore.kinematics import VehicleLimits, step_point_mass, thrust_direction
from swarmcore.multirotor import AirframeConfig, Multirotor, heading_of
from swarmcore.world import BatchedWorld

DT = 0.02
BAND = (0.0, 10_000.0)


def _fly(
    model: Multirotor,
    limits: VehicleLimits,
    action: torch.Tensor,
    seconds: float,
    yaw_sp: torch.Tensor | None = None,
    noise_seed: int | None = None,
) -> list[tuple[torch.Tensor, ...]]:
    shape = action.shape[:-1]
    pos = torch.zeros(*shape, 3)
    pos[..., 2] = 100.0
    vel = torch.zeros(*shape, 3)
    z = torch.zeros(*shape, 3)
    z[..., 2] = 1.0
    yaw = torch.zeros(*shape)
    gen = torch.Generator().manual_seed(noise_seed) if noise_seed is not None else None
    model.yaw_sp_rad = yaw_sp
    out = []
    for _ in range(round(seconds / DT)):
        noise = torch.randn(*shape, 3, generator=gen) if gen is not None else None
        pos, vel, z, yaw = model.step(pos, vel, z, yaw, action, limits, DT, BAND, noise)
        out.append((pos, vel, z, yaw, model.tilt_error_rad.clone()))
    return out


def _limits(v_max: float = 20.0, tilt_deg: float = 50.0) -> VehicleLimits:
    return VehicleLimits(v_max, 2.0, math.radians(tilt_deg), 0.2, 0.0)


def _level_at_tilt(tilt: float, azimuth: float) -> torch.Tensor:
    """The action that tilts by ``tilt`` toward ``azimuth`` (ENU) holding altitude."""
    return torch.tensor([[[math.pi / 2 - tilt, azimuth, 1.0 / math.cos(tilt)]]])


def test_a_commanded_attitude_moves_the_vehicle_the_right_way() -> None:
    limits = _limits()
    still = AirframeConfig(gust_sigma_m_s=0.0)
    for azimuth, expected in ((0.0, (1, 0)), (math.pi / 2, (0, 1)), (math.pi, (-1, 0))):
        run = _fly(Multirotor((1, 1), limits, still), limits, _level_at_tilt(0.3, azimuth), 4.0)
        pos = run[-1][0][0, 0]
        assert float(pos[0]) * expected[0] >= 0 and float(pos[1]) * expected[1] >= 0
        assert math.hypot(float(pos[0]), float(pos[1])) > 10.0
        assert abs(float(pos[2]) - 100.0) < 3.0  # holds altitude at n = 1 / cos(tilt)
        # Its velocity points where the thrust leans.
        vel = run[-1][1][0, 0]
        assert float(vel[0] * expected[0] + vel[1] * expected[1]) > 0.95 * float(vel[:2].norm())


@pytest.mark.parametrize(("v_top", "tilt_deg"), [(None, 50.0), (13.0, 35.0)])
def test_drag_sets_the_top_speed_at_the_tilt_limit(v_top: float | None, tilt_deg: float) -> None:
    limits = _limits(20.0, tilt_deg)
    tilt = limits.tilt_max_rad
    model = Multirotor((1, 1), limits, AirframeConfig(v_top_m_s=v_top, gust_sigma_m_s=0.0))
    # Ask for more than the limit: the tilt is clamped to it.
    action = _level_at_tilt(tilt + 0.3, 0.7)
    action[..., 2] = 1.0 / math.cos(tilt)
    run = _fly(model, limits, action, 40.0)
    speed = float(run[-1][1][0, 0, :2].norm())
    target = v_top if v_top is not None else limits.v_max_m_s
    assert speed == pytest.approx(target, rel=0.03)
    achieved_tilt = math.acos(float(run[-1][2][0, 0, 2]))
    assert achieved_tilt == pytest.approx(tilt, abs=math.radians(1.0))


def test_yaw_slews_at_its_limit_while_the_tilt_is_tracked() -> None:
    limits = _limits()
    af = AirframeConfig(gust_sigma_m_s=0.0)
    model = Multirotor((1, 1), limits, af)
    yaw_sp = torch.tensor([[math.pi * 0.9]])  # a half turn asked at once
    run = _fly(model, limits, _level_at_tilt(0.5, 1.0), 4.0, yaw_sp=yaw_sp)
    yaws = [float(r[3][0, 0]) for r in run]
    tilt_err = [float(r[4][0, 0]) for r in run]
    # Tilt settles first (within half a second) and stays tracked through the slew.
    assert max(tilt_err[25:]) < math.radians(3.0)
    # Then the heading turns at the slew limit, not faster.
    rates = [(b - a) / DT for a, b in itertools.pairwise(yaws[30:101])]
    assert max(rates) <= af.yaw_rate_max_rad_s * 1.02
    assert statistics_mean(rates) == pytest.approx(af.yaw_rate_max_rad_s, rel=0.1)
    assert yaws[-1] == pytest.approx(math.pi * 0.9, abs=0.05)


def test_the_world_step_does_not_change_the_flight() -> None:
    """A 0.1 s world step (the scenarios', the mock's) flies as 0.01 s steps do: the
    model substeps its fast loops (a 0.05 s rate loop stepped at 0.1 s oscillates)."""
    limits = _limits()
    ends = []
    for dt in (0.1, 0.01):
        model = Multirotor((1, 1), limits, AirframeConfig(gust_sigma_m_s=0.0))
        pos, vel = torch.tensor([[[0.0, 0.0, 100.0]]]), torch.zeros(1, 1, 3)
        z, yaw = torch.tensor([[[0.0, 0.0, 1.0]]]), torch.zeros(1, 1)
        model.yaw_sp_rad = torch.tensor([[2.0]])
        errs = []
        for k in range(round(6.0 / dt)):
            az = 0.5 if k * dt < 3.0 else 2.5  # a reversal half-way
            action = _level_at_tilt(0.6, az)
            pos, vel, z, yaw = model.step(pos, vel, z, yaw, action, limits, dt, BAND, None)
            errs.append(float(model.tilt_error_rad[0, 0]))
        ends.append((pos, vel, yaw, errs[-1]))
        assert max(errs[round(1.0 / dt) : round(3.0 / dt)]) < math.radians(1.0)
    (p1, v1, y1, e1), (p2, v2, y2, e2) = ends
    assert torch.allclose(v1, v2, atol=0.3) and torch.allclose(p1, p2, atol=2.0)
    assert abs(float(y1 - y2)) < 0.05 and max(e1, e2) < math.radians(1.0)


def statistics_mean(xs: list[float]) -> float:
    return sum(xs) / len(xs)


def test_same_seed_same_flight_and_gusts_move_it() -> None:
    limits = _limits()
    action = _level_at_tilt(0.2, 0.0).expand(2, 3, 3).clone()
    a = _fly(Multirotor((2, 3), limits), limits, action, 3.0, noise_seed=4)[-1][0]
    b = _fly(Multirotor((2, 3), limits), limits, action, 3.0, noise_seed=4)[-1][0]
    c = _fly(Multirotor((2, 3), limits), limits, action, 3.0, noise_seed=5)[-1][0]
    assert torch.equal(a, b)
    assert not torch.equal(a, c)


def test_heading_of_inverts_body_axes() -> None:
    from swarmcore.kinematics import body_axes

    gen = torch.Generator().manual_seed(0)
    z = thrust_direction(
        math.pi / 2 - 0.8 * torch.rand(64, generator=gen), 6.0 * torch.rand(64, generator=gen)
    )
    yaw = 6.0 * torch.rand(64, generator=gen) - 3.0
    rot = body_axes(z, yaw)
    assert torch.allclose(body_axes(z, heading_of(rot)), rot, atol=1e-5)


def test_the_world_flies_the_multirotor_and_the_point_mass_stays_as_it_was() -> None:
    sc = load_scenario("3v1-fan")
    action = torch.tensor([[[1.2, 0.3, 1.1], [1.0, -2.0, 1.3], [1.4, 2.5, 0.9]]] * 2)
    plain = BatchedWorld(sc, 2, seed=2)
    multi = BatchedWorld(sc, 2, seed=2, dynamics="multirotor")
    assert plain.multirotor is None and plain.pursuer_step is step_point_mass
    for _ in range(50):
        plain.step(action)
        multi.step(action)
    # The point mass as it was before the multirotor existed (main at dbb03c4).
    before = torch.tensor(
        [[-434.934, 91.031, 97.959], [-507.052, -243.639, 126.322], [-25.521, -294.403, 91.575]]
    )
    assert torch.allclose(plain.p_pos[1], before, atol=2e-3)
    e_before = torch.tensor([[-62.245, -84.549, 148.214], [-75.948, 39.759, 125.874]])
    assert torch.allclose(plain.e_pos[:, 0], e_before, atol=2e-3)
    assert not torch.allclose(plain.p_pos, multi.p_pos, atol=1.0)  # the multirotor flies otherwise


def test_a_world_reset_puts_the_multirotor_back_in_hover() -> None:
    sc = load_scenario("3v1-fan")
    world = BatchedWorld(sc, 3, seed=1, dynamics="multirotor")
    mr = world.multirotor
    assert mr is not None and mr.rates_rad_s.shape == (3, sc.n_pursuers, 3)
    for k in range(20):  # a turn at the end: the body still rotating
        world.step(torch.tensor([[[0.6, 1.0 if k < 19 else 2.5, 1.8]] * sc.n_pursuers] * 3))
    assert float(mr.rates_rad_s.abs().max()) > 0.1 and float(mr.thrust_n.max()) > 1.2
    assert float(mr.wind_enu_m_s.abs().max()) > 0.0  # the world's noise drives the gusts
    world.reset(torch.tensor([False, True, False]))
    assert float(mr.rates_rad_s[1].abs().max()) == 0.0 and bool((mr.thrust_n[1] == 1.0).all())
    assert float(mr.wind_enu_m_s[1].abs().max()) == 0.0
    assert float(mr.rates_rad_s[0].abs().max()) > 0.1


def test_thrust_follows_a_step_with_the_motor_lag_through_the_thrust_curve() -> None:
    limits = _limits()
    af = AirframeConfig(gust_sigma_m_s=0.0)
    model = Multirotor((1, 1), limits, af)
    up = torch.tensor([[[math.pi / 2, 0.0, 1.6]]])
    n = [float(model.thrust_n[0, 0])]
    for _ in range(10):
        _step_once(model, limits, up, 0.0025)
        n.append(float(model.thrust_n[0, 0]))
    # First order: 63 % of the step after one time constant (0.0125 s up), not at once.
    assert n[5] == pytest.approx(1.0 + 0.6 * (1 - math.exp(-1)), abs=0.01)
    assert n[1] < 1.2
    down = torch.tensor([[[math.pi / 2, 0.0, 0.6]]])
    model.thrust_n.fill_(1.6)
    for _ in range(10):
        _step_once(model, limits, down, 0.0025)
    # Down is slower (0.025 s): after 0.025 s, 63 % of the way down.
    assert float(model.thrust_n[0, 0]) == pytest.approx(1.6 - 1.0 * (1 - math.exp(-1)), abs=0.01)
    # An autopilot that believes the wrong curve gets the wrong thrust.
    wrong = Multirotor((1, 1), limits, AirframeConfig(thrust_expo_param=0.0, gust_sigma_m_s=0.0))
    for _ in range(200):
        _step_once(wrong, limits, up, 0.0025)
    assert float(wrong.thrust_n[0, 0]) < 1.6 - 0.1


def _step_once(model: Multirotor, limits: VehicleLimits, action: torch.Tensor, dt: float) -> None:
    pos = torch.tensor([[[0.0, 0.0, 100.0]]])
    z = torch.tensor([[[0.0, 0.0, 1.0]]])
    model.step(pos, torch.zeros(1, 1, 3), z, torch.zeros(1, 1), action, limits, dt, BAND, None)


def test_the_tilt_comes_first_the_heading_waits() -> None:
    """A reversal of the thrust direction and a heading change at once: while the tilt
    error is large the heading does not move (thrust-vector priority)."""
    limits = _limits()
    model = Multirotor((1, 1), limits, AirframeConfig(gust_sigma_m_s=0.0))
    run = _fly(model, limits, _level_at_tilt(0.6, 0.0), 2.0, yaw_sp=torch.tensor([[0.0]]))
    pos, vel, z, yaw = run[-1][:4]
    model.yaw_sp_rad = torch.tensor([[1.5]])
    reverse = _level_at_tilt(0.6, math.pi)
    yaws, errs = [], []
    for _ in range(100):
        pos, vel, z, yaw = model.step(pos, vel, z, yaw, reverse, limits, DT, BAND, None)
        yaws.append(abs(float(yaw[0, 0])))
        errs.append(float(model.tilt_error_rad[0, 0]))
    big = [y for y, e in zip(yaws, errs, strict=True) if e > math.radians(30.0)]
    assert len(big) >= 5  # a 69 degree reversal takes a while at 220 deg/s
    assert max(big) < math.radians(2.0)
    assert errs[-1] < math.radians(2.0) and yaws[-1] > 1.0


def test_bad_options() -> None:
    sc = load_scenario("3v1-fan")
    with pytest.raises(SitlConfigError, match="dynamics"):
        MockSitl(sc, dynamics="rocket", gcs=None)  # type: ignore[arg-type]
    with pytest.raises(SitlConfigError, match="airframe"):
        MockSitl(sc, airframe=AirframeConfig(v_top_m_s=12.0), gcs=None)
    with pytest.raises(ValueError, match="v_top_m_s"):
        AirframeConfig(v_top_m_s=-3.0)
    with pytest.raises(ValueError, match="'rocket'"):
        BatchedWorld(sc, 1, dynamics="rocket")


async def test_the_mock_flies_an_attitude_setpoint_as_a_multirotor() -> None:
    """On a paced lockstep clock: the world never skips a step on a slow host, and the
    pymavlink client's real-time setpoints keep up with simulated time."""
    clock = VirtualClock(max_speedup=2.0)
    airframe = AirframeConfig(v_top_m_s=12.0)
    async with open_fleet(
        dynamics="multirotor", airframe=airframe, speedup=1.0, clock=clock, wait_heartbeat=False
    ) as (sitl, gcs):
        clock.start()
        try:
            await gcs.wait_heartbeat(1)
            assert sitl.dynamics is not None and sitl.dynamics.v_top_m_s == 12.0
            # Pitch nose down 25 degrees, heading north: a multirotor accelerates north.
            q = q_from_euler_ned(0.0, math.radians(-25.0), 0.0)
            task = asyncio.create_task(stream_attitude(gcs, 1, q, 0.62))
            try:
                custom = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
                while await gcs.command(1, mavlink.MAV_CMD_DO_SET_MODE, custom, 6, 0) != 0:
                    await asyncio.sleep(0.05)
                start = sitl.truth().p_pos[0, 0].clone()
                t0 = sitl.sim_time_s
                while sitl.sim_time_s < t0 + 8.0:
                    await asyncio.sleep(0.05)
                # ATTITUDE's body rates are the multirotor's own (FLU to FRD).
                rates = sitl.dynamics.rates_rad_s[0, 0].tolist()
                got = sitl.vehicle(1).snapshot.rates_frd_rad_s
                assert got == pytest.approx((rates[0], -rates[1], -rates[2]), abs=1e-6)
                moved = sitl.truth().p_pos[0, 0] - start
                heading = sitl.truth().p_rpy[0, 0, 2]
            finally:
                task.cancel()
        finally:
            await clock.stop()
    assert sitl.skipped_steps == 0
    assert float(moved[1]) > 40.0  # north is +y in ENU (4.6 m/s^2 at 25 degrees)
    assert abs(float(moved[0])) < 0.3 * float(moved[1])
    assert abs(math.remainder(float(heading) - math.pi / 2, 2 * math.pi)) < 0.2
