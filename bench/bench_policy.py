"""Policy benchmarks: env throughput, DDPG update cost, one policy tick's latency.

Prints measured figures, each beside a baseline measured in the same run:

- env-steps/s of the batched training env (``n_envs`` episodes per step), against the
  bare ``BatchedWorld`` (the env's own overhead: observation, reward, resets);
- one DDPG update (critic + actor) of BRNN and MADDPG at the training batch size, and
  the training loop's transitions per second (an env step plus its update);
- one policy tick at batch 1 with 5 pursuers (5v2): observation builder, BRNN actor,
  action head, as the bridge calls it, against the rule-based pursuer's tick;
- one step of an evolution-strategies population (``policy/es.py``: 33 BRNN candidates x
  64 episodes of 3v1-fan): the one batched actor call against a Python loop over the
  candidates' actors, and the whole step (observations, actors, world).

Run: ``.venv/bin/python bench/bench_policy.py [--threads 1]``.
"""

from __future__ import annotations

import argparse
import copy
import statistics
import time
from collections.abc import Callable

import torch

from policy.action_head import unit_to_action
from policy.candidates import FlatActor
from policy.ddpg import DDPGLearner, make_networks
from policy.env import PursuitEnv
from policy.heuristic import HeuristicPursuer
from policy.learned import load_policy, shipped_checkpoint
from policy.obs import build_observations
from policy.replay import ReplayBuffer
from policy.train import TrainConfig, _Run
from swarmcore import load_scenario
from swarmcore.world import BatchedWorld


def _time(fn: Callable[[], object], n: int, warm: int = 5) -> list[float]:
    for _ in range(warm):
        fn()
    out = []
    for _ in range(n):
        t = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--n-envs", type=int, default=128)
    ap.add_argument("--batch", type=int, default=256)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    print(f"torch {torch.__version__}, {args.threads} thread(s)")

    sc = load_scenario("3v1-fan")
    env = PursuitEnv(sc, args.n_envs, seed=0)
    world = BatchedWorld(sc, args.n_envs, seed=0)
    zero_u = torch.zeros(args.n_envs, sc.n_pursuers, 3)
    hover = torch.zeros(args.n_envs, sc.n_pursuers, 3)
    hover[..., 0], hover[..., 2] = 1.5, 1.0
    t_env = statistics.median(_time(lambda: env.step(zero_u), 100))
    t_world = statistics.median(_time(lambda: world.step(hover), 100))
    print(f"env step ({args.n_envs} episodes): {1e3 * t_env:.2f} ms = "
          f"{args.n_envs / t_env:,.0f} env-steps/s; bare world {1e3 * t_world:.2f} ms "
          f"(env/world {t_env / t_world:.2f}x)")

    for algo in ("brnn", "maddpg"):
        actor, critic = make_networks(algo, sc.n_pursuers, env.spec.n_features, 64)  # type: ignore[arg-type]
        lr = DDPGLearner(actor, critic, lr_actor=1e-3, lr_critic=1e-3, gamma=0.95, tau=0.01,
                         grad_clip=1.0)
        lr.set_anchor()
        buf = ReplayBuffer(50_000, sc.n_pursuers, env.spec.n_features)
        for _ in range(20):
            buf.add(env.step(zero_u))

        def update(lr: DDPGLearner = lr, buf: ReplayBuffer = buf) -> None:
            b = buf.sample(args.batch)
            lr.update_critic(b)
            lr.update_actor(b, 1.0, 2.5)
            lr.soft_update()

        t_upd = statistics.median(_time(update, 30))
        print(f"{algo}: one update (critic+actor, batch {args.batch}) {1e3 * t_upd:.1f} ms; "
              f"training loop ~{args.n_envs / (t_upd + t_env):,.0f} transitions/s "
              f"(~{1 / (t_upd + t_env):.1f} env steps/s)")

    sc5 = load_scenario("5v2")
    path = shipped_checkpoint("brnn", "5v2")
    if path is None:  # no shipped checkpoint yet: an untrained actor of the same shape
        run = _Run(TrainConfig(scenario="5v2", algo="brnn", episodes=1, n_envs=1), sc5,
                   __import__("pathlib").Path("/tmp/bench_policy"))
        path = run.save_actor("untrained.safetensors")
    pol = load_policy(path, sc5)
    heur = HeuristicPursuer(sc5)
    state = BatchedWorld(sc5, 1, seed=0).team_state()
    with torch.inference_mode():
        t_pol = _time(lambda: pol.act(state), 2000, warm=50)
        t_heu = _time(lambda: heur.act(state), 2000, warm=50)
    p50, p99 = statistics.median(t_pol), sorted(t_pol)[int(0.99 * len(t_pol))]
    print(f"policy tick, batch 1, 5 pursuers ({path.name}): median {1e3 * p50:.3f} ms, "
          f"p99 {1e3 * p99:.3f} ms; heuristic median {1e3 * statistics.median(t_heu):.3f} ms "
          f"(ratio {p50 / statistics.median(t_heu):.1f}x)")

    es_population_step(load_policy(shipped_checkpoint("brnn", "3v1-fan") or path, sc), sc)


def es_population_step(pol: object, sc: object, cands: int = 33, eps: int = 64) -> None:
    flat = FlatActor(pol.actor)  # type: ignore[attr-defined]
    theta = flat.vector()
    flats = theta + 0.01 * torch.randn(cands, theta.numel())
    world = BatchedWorld(sc, cands * eps, seed=0, copies=cands)  # type: ignore[arg-type]
    obs = build_observations(world.team_state(), pol.spec)  # type: ignore[attr-defined]
    obs_c = obs.view(cands, eps, *obs.shape[1:])
    actors = []
    for k in range(cands):
        a = copy.deepcopy(pol.actor)  # type: ignore[attr-defined]
        FlatActor(a).load(flats[k])
        actors.append(a)
    with torch.inference_mode():
        prepared = flat.prepare(flats)  # once a generation, as policy.es does
        t_vmap = statistics.median(_time(lambda: flat.forward_prepared(prepared, obs_c), 20))
        t_loop = statistics.median(_time(lambda: [a(obs_c[k]) for k, a in enumerate(actors)], 20))

        def step() -> None:
            o = build_observations(world.team_state(), pol.spec)  # type: ignore[attr-defined]
            u = flat.forward_prepared(prepared, o.view(cands, eps, *o.shape[1:]))
            world.step(unit_to_action(u.reshape(o.shape[0], -1, 3), pol.limits, pol.head))  # type: ignore[attr-defined]

        t_step = statistics.median(_time(step, 20))
    print(f"ES population ({cands} candidates x {eps} episodes, 3v1-fan): batched actors "
          f"{1e3 * t_vmap:.1f} ms, loop over candidates {1e3 * t_loop:.1f} ms "
          f"(loop/batched {t_loop / t_vmap:.1f}x); whole step {1e3 * t_step:.1f} ms = "
          f"{cands * eps / t_step:,.0f} episode-steps/s")


if __name__ == "__main__":
    main()
