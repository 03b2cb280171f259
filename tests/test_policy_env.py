"""Training env: determinism, in-place resets with terminal observations, truncation."""

from __future__ import annotations

import torch

from policy.env import PursuitEnv
from policy.replay import ReplayBuffer
from swarmcore import load_scenario
from swarmcore.world import Outcome

torch.set_num_threads(1)


def _roll(seed: int, steps: int) -> list[torch.Tensor]:
    env = PursuitEnv(load_scenario("3v1-fan"), 4, seed=seed)
    act = torch.zeros(4, 3, 3)
    act[..., 0] = 0.3
    out = []
    for _ in range(steps):
        tr = env.step(act)
        out += [tr.obs, tr.reward]
    return out


def test_same_seed_same_rollout_other_seed_differs() -> None:
    torch.manual_seed(123)
    a = _roll(5, 20)
    torch.manual_seed(999)  # the caller's global RNG must not matter
    b = _roll(5, 20)
    c = _roll(6, 20)
    assert all(torch.equal(x, y) for x, y in zip(a, b, strict=True))
    assert not all(torch.equal(x, y) for x, y in zip(a, c, strict=True))


def test_finished_episode_keeps_terminal_obs_and_resets() -> None:
    sc = load_scenario("3v1-fan")
    env = PursuitEnv(sc, 3, seed=0)
    # Episode 1 is forced into an escape: put its evader beyond the rim.
    env.world.e_pos[1, 0, 0] = sc.arena.radius_m + 50.0
    env.obs = env.observe()
    tr = env.step(torch.zeros(3, 3, 3))
    assert tr.done.tolist() == [False, True, False]
    assert tr.terminal.tolist() == [False, True, False]
    assert float(tr.reward[1].max()) < -1.0  # the escape penalty
    assert not torch.equal(tr.next_obs[1], env.obs[1])  # terminal obs kept, env reset
    assert int(env.world.step_count[1]) == 0
    assert env.stats.success == [False]


def test_time_limit_is_not_terminal() -> None:
    sc = load_scenario("3v1-fan")
    env = PursuitEnv(sc, 2, seed=0)
    env.world.step_count[:] = env.world.max_steps - 1
    tr = env.step(torch.zeros(2, 3, 3))
    timed_out = tr.done & (env.world.outcome != int(Outcome.ESCAPED))
    assert bool(tr.done.all())
    assert tr.terminal.tolist() == [False, False]
    assert bool(timed_out.all())
    buf = ReplayBuffer(10, 3, env.spec.n_features)
    buf.add(tr)
    assert buf.not_terminal[:2].tolist() == [1.0, 1.0]  # bootstrapped
