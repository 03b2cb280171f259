"""What the safety layer costs in captures: the same seeded episodes with and without it.

Batched world (no MAVLink), the policy's actions through :class:`SafetyLayer` per
episode exactly as the controller applies them, outcomes counted. Rows: no layer (the
baseline of the same run), the default layer, geofence only, and a 15 m separation.

    .venv/bin/python bench/bench_safety.py --scenario 3v1-triangle --policy heuristic --episodes 100

``--dynamics multirotor`` flies the pursuers as the multirotor model
(``swarmcore.multirotor``) instead of the point mass, ``--v-top`` its top speed at the
tilt limit (default the scenario's ``v_max_m_s``). ``--rows`` picks rows by number.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--scenario", default="3v1-triangle")
    ap.add_argument("--policy", default="heuristic")
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--dynamics", default="pointmass", choices=["pointmass", "multirotor"])
    ap.add_argument("--v-top", type=float, default=None, help="the multirotor's top speed, m/s")
    ap.add_argument("--rows", default="1,2,3,4", help="rows to fly, by number (1: no layer)")
    args = ap.parse_args()

    import torch

    torch.set_num_threads(1)
    from policy.registry import resolve_policy
    from swarmcore.multirotor import AirframeConfig
    from swarmcore.scenario import load_scenario
    from swarmcore.world import BatchedWorld, Outcome, limits_of
    from swarmctl.safety import SafetyConfig, SafetyLayer

    if args.v_top is not None and args.dynamics != "multirotor":
        ap.error("--v-top is the multirotor's (--dynamics multirotor)")

    sc = load_scenario(args.scenario)
    policy = resolve_policy(args.policy, sc)
    bounds = limits_of(sc.pursuer).bounds
    rows: list[tuple[str, SafetyConfig | None]] = [
        ("no safety layer (baseline)", None),
        ("default layer", SafetyConfig()),
        ("geofence only", SafetyConfig(min_separation_m=0.0)),
        ("separation 15 m", SafetyConfig(min_separation_m=15.0)),
    ]
    picks = [k.strip() for k in args.rows.split(",")]
    if not all(k.isdigit() and 1 <= int(k) <= len(rows) for k in picks):
        ap.error(f"--rows takes numbers 1-{len(rows)}, got {args.rows!r}")
    rows = [rows[int(k) - 1] for k in picks]
    n = args.episodes
    airframe = AirframeConfig(v_top_m_s=args.v_top) if args.dynamics == "multirotor" else None
    v_top = f" (top speed {args.v_top:g} m/s)" if args.v_top is not None else ""
    print(
        f"{sc.label}, {policy.name}, {n} episodes (seed {args.seed}), "
        f"{args.dynamics}{v_top}, world only"
    )
    print(f"{'':28} {'captured':>9} {'escaped':>8} {'timeout':>8} {'d vs base':>9} {'s':>6}")
    base = None
    for label, cfg in rows:
        t0 = time.perf_counter()
        world = BatchedWorld(sc, n, seed=args.seed, dynamics=args.dynamics, airframe=airframe)
        layers = [SafetyLayer(sc, bounds, cfg) for _ in range(n)] if cfg is not None else None
        outcome = torch.zeros(n, dtype=torch.long)
        finished = torch.zeros(n, dtype=torch.bool)
        for _ in range(int(sc.timing.max_time_s / sc.timing.dt_s) + 2):
            st = world.team_state()
            with torch.inference_mode():
                act = bounds.clamp(policy.act(st))
            if layers is not None:
                act = torch.stack(
                    [
                        layers[i].apply(st.p_pos[i], st.p_vel[i], st.p_active[i], act[i])
                        for i in range(n)
                    ]
                )
                own_fit = getattr(policy, "drag", None)
                if own_fit is not None:  # what flew, as the controller tells its drag fit
                    own_fit.commanded(act)
            res = world.step(act)
            new = res.done & ~finished
            outcome[new] = res.outcome[new]
            finished |= res.done
            if bool(finished.all()):
                break
        counts = {o.name: int((outcome == int(o)).sum()) for o in Outcome}
        rate = counts["CAPTURED"] / n * 100
        base = rate if base is None else base
        print(
            f"{label:28} {rate:8.1f}% {counts['ESCAPED']:8d} {counts['TIMEOUT']:8d} "
            f"{rate - base:+8.1f}p {time.perf_counter() - t0:6.1f}"
        )


if __name__ == "__main__":
    main()
