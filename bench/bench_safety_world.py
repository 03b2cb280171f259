"""What the bridge's safety layer costs the policy, in the batched world (no MAVLink).

    .venv/bin/python bench/bench_safety_world.py [--scenario 3v1-fan] [--episodes 60]
        [--policy heuristic]

Each seed is flown twice from the same deployment and noise: plain, and with
``swarmctl.safety.SafetyLayer`` between the policy and the world, as the controller puts
it between the policy and the link. The gap is the part of the sim-to-bridge gap that
the safety layer causes, free of link latency and machine load.
"""

from __future__ import annotations

import argparse

import torch

from policy.registry import resolve_policy
from sitl_mock import BatchedWorld, Outcome, load_scenario
from sitl_mock.world import limits_of
from swarmctl.safety import SafetyLayer


def fly(name: str, policy_spec: str, seed: int, safe: bool) -> tuple[bool, dict[str, object]]:
    sc = load_scenario(name)
    policy = resolve_policy(policy_spec, sc)
    world = BatchedWorld(sc, 1, seed=seed)
    layer = SafetyLayer(sc, limits_of(sc.pursuer).bounds)
    with torch.inference_mode():
        for _ in range(world.max_steps):
            state = world.team_state()
            action = policy.act(state)
            if safe:
                action = layer.apply(
                    state.p_pos[0], state.p_vel[0], state.p_active[0], action[0]
                ).unsqueeze(0)
            world.step(action)
            if not bool(world.running.any()):
                break
    return int(world.outcome[0]) == Outcome.CAPTURED, layer.stats.as_dict()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="3v1-fan")
    ap.add_argument("--episodes", type=int, default=60)
    ap.add_argument("--policy", default="heuristic")
    args = ap.parse_args()
    torch.set_num_threads(1)
    plain = safe = 0
    fence = sep = 0
    for seed in range(args.episodes):
        plain += fly(args.scenario, args.policy, seed, False)[0]
        ok, stats = fly(args.scenario, args.policy, seed, True)
        safe += ok
        fence += int(stats["geofence_corrections"])  # type: ignore[call-overload]
        sep += int(stats["separation_corrections"])  # type: ignore[call-overload]
    n = args.episodes
    print(f"{args.scenario}, {args.policy}, {n} seeds from 0")
    print(f"success plain {100 * plain / n:.1f} %, with the safety layer {100 * safe / n:.1f} %")
    print(f"corrections per episode: geofence {fence / n:.1f}, separation {sep / n:.1f}")


if __name__ == "__main__":
    main()
