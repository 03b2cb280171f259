"""The rule-based pursuer's velocity loop (``policy.heuristic``): it holds its commanded
speed under drag it has to find for itself, and finds none in the frozen point mass."""

from __future__ import annotations

import dataclasses
import math

import pytest
import torch

from policy.heuristic import DragObserver, HeuristicPursuer, body_z_of
from swarmcore import load_scenario
from swarmcore.kinematics import GRAVITY_M_S2, attitude_rpy, step_point_mass
from swarmcore.multirotor import AirframeConfig, Multirotor
from swarmcore.world import TeamState, limits_of

SC = load_scenario("3v1-fan")
LIMITS = limits_of(SC.pursuer)
BAND = (20.0, 10_000.0)
N = 4  # vehicles, one batch row each


def _chase(
    pol: HeuristicPursuer,
    dynamics: str,
    seconds: float,
    v_top: float | None = None,
    *,
    thrust_flown: float = 1.0,
    tell: bool = True,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Pursuers chasing a target 50 km east for ``seconds``: ``(speeds (steps, N), vel)``.

    ``thrust_flown``: the load factor flown is this share of the one asked for (what a
    safety layer or a tilt clip between policy and vehicle does), and ``tell`` whether
    the pursuer's drag fit is told so (``drag.commanded``, as the controller tells it)."""
    dt = SC.timing.dt_s
    pos = torch.zeros(N, 1, 3)
    pos[..., 2] = 120.0
    vel = torch.zeros(N, 1, 3)
    z = torch.zeros(N, 1, 3)
    z[..., 2] = 1.0
    yaw = torch.zeros(N, 1)
    mr = Multirotor((N, 1), LIMITS, AirframeConfig(v_top_m_s=v_top))
    step = mr.step if dynamics == "multirotor" else step_point_mass
    gen = torch.Generator().manual_seed(7)
    target = torch.tensor([50_000.0, 3_000.0, 120.0]).expand(N, 1, 3)
    speeds = []
    for k in range(round(seconds / dt)):
        state = TeamState(
            p_pos=pos,
            p_vel=vel,
            p_rpy=attitude_rpy(z, yaw),
            p_active=torch.ones(N, 1, dtype=torch.bool),
            e_pos=target,
            e_vel=torch.zeros(N, 1, 3),
            e_active=torch.ones(N, 1, dtype=torch.bool),
            t_s=torch.full((N,), k * dt),
        )
        with torch.inference_mode():
            act = pol.act(state)
        if thrust_flown != 1.0:
            act = act.clone()
            act[..., 2] *= thrust_flown
            if tell and pol.drag is not None:
                pol.drag.commanded(act)
        noise = torch.randn(N, 1, 3, generator=gen)
        pos, vel, z, yaw = step(pos, vel, z, yaw, act, LIMITS, dt, BAND, noise)
        speeds.append(torch.linalg.vector_norm(vel[:, 0], dim=-1))
    return torch.stack(speeds), vel


def test_body_z_inverts_attitude_rpy() -> None:
    gen = torch.Generator().manual_seed(0)
    z = torch.randn(200, 3, generator=gen) + torch.tensor([0.0, 0.0, 2.5])
    z = z / torch.linalg.vector_norm(z, dim=-1, keepdim=True)
    yaw = (torch.rand(200, generator=gen) * 2 - 1) * math.pi
    assert torch.allclose(body_z_of(attitude_rpy(z, yaw)), z, atol=1e-5)


def test_holds_its_speed_under_drag_where_the_p_loop_did_not() -> None:
    v_max = LIMITS.v_max_m_s
    old, _ = _chase(HeuristicPursuer(SC, drag_ff=False), "multirotor", 25.0)
    new_pol = HeuristicPursuer(SC)
    new, _ = _chase(new_pol, "multirotor", 25.0)
    # The last 5 s: the P loop settles where its error pays for the drag (15.4 m/s).
    assert float(old[-50:].mean()) < 0.8 * v_max
    assert float(new[-50:].min()) > 0.95 * v_max
    # The fit found the airframe's drag (k = g tan(tilt_max) / v_top^2) within 20 % (gusts).
    k_true = GRAVITY_M_S2 * math.tan(LIMITS.tilt_max_rad) / v_max**2
    k = new_pol.drag.k_1_m if new_pol.drag is not None else None
    assert k is not None
    assert torch.allclose(k, torch.full_like(k, k_true), rtol=0.2)


@pytest.mark.parametrize("tell", [True, False])
def test_the_fit_compares_the_thrust_flown(tell: bool) -> None:
    """Something between the pursuer and the vehicle (the bridge's safety layer, the
    vehicle's own tilt clip) flies 80 % of the thrust asked for: told what was flown, the
    fit still finds the airframe's drag; not told, it takes the missing thrust for drag."""
    pol = HeuristicPursuer(SC)
    _chase(pol, "multirotor", 25.0, thrust_flown=0.8, tell=tell)
    k_true = GRAVITY_M_S2 * math.tan(LIMITS.tilt_max_rad) / LIMITS.v_max_m_s**2
    k = pol.drag.k_1_m if pol.drag is not None else None
    assert k is not None
    found = torch.allclose(k, torch.full_like(k, k_true), rtol=0.2)
    assert found == tell, (k, k_true)


def test_a_slower_airframe_it_does_not_know() -> None:
    """v_top 14 m/s (a stock SITL copter): the tilt limit caps the speed; the loop gets
    nearer that cap than the P loop and stays finite, at the tilt limit."""
    old, _ = _chase(HeuristicPursuer(SC, drag_ff=False), "multirotor", 25.0, v_top=14.0)
    new, vel = _chase(HeuristicPursuer(SC), "multirotor", 25.0, v_top=14.0)
    assert bool(torch.isfinite(vel).all())
    assert float(new[-50:].mean()) > 0.97 * 14.0
    assert float(new[-50:].mean()) > float(old[-50:].mean()) + 1.0


def test_finds_no_drag_in_the_point_mass() -> None:
    """Noise and the speed clip are no drag: the fit stays near zero and the actions are
    the P loop's."""
    pol = HeuristicPursuer(SC)
    speeds, _ = _chase(pol, "pointmass", 30.0)
    assert pol.drag is not None and pol.drag.k_1_m is not None
    k_top = GRAVITY_M_S2 * math.tan(LIMITS.tilt_max_rad) / LIMITS.v_max_m_s**2
    assert float(pol.drag.k_1_m.max()) < 0.03 * k_top
    ref, _ = _chase(HeuristicPursuer(SC, drag_ff=False), "pointmass", 30.0)
    gap = (speeds - ref).abs()
    assert float(gap.max()) < 0.2 and float(gap.mean()) < 0.02, (gap.max(), gap.mean())


def test_state_follows_the_episodes() -> None:
    """The same t_s twice gives the same action; t_s going back restarts the fit; another
    shape starts a new one."""
    pol = HeuristicPursuer(SC)
    _chase(pol, "multirotor", 10.0)
    assert pol.drag is not None
    k_before = pol.drag.k_1_m
    assert k_before is not None and float(k_before.min()) > 0.0
    state = TeamState(
        p_pos=torch.zeros(N, 1, 3),
        p_vel=torch.full((N, 1, 3), 5.0),
        p_rpy=torch.zeros(N, 1, 3),
        p_active=torch.ones(N, 1, dtype=torch.bool),
        e_pos=torch.full((N, 1, 3), 500.0),
        e_vel=torch.zeros(N, 1, 3),
        e_active=torch.ones(N, 1, dtype=torch.bool),
        t_s=torch.zeros(N),
    )
    a1 = pol.act(state)
    a2 = pol.act(state)
    assert torch.equal(a1, a2)
    k_after = pol.drag.k_1_m
    assert k_after is not None and float(k_after.max()) == 0.0
    wide = dataclasses.replace(
        state,
        p_pos=torch.zeros(N, 3, 3),
        p_vel=torch.zeros(N, 3, 3),
        p_rpy=torch.zeros(N, 3, 3),
        p_active=torch.ones(N, 3, dtype=torch.bool),
    )
    assert pol.act(wide).shape == (N, 3, 3)


def test_bad_memory_is_refused() -> None:
    with pytest.raises(ValueError, match=r"memory_s must be positive, got -1\.0"):
        DragObserver(LIMITS, memory_s=-1.0)
