"""Transfer: every shipped policy and the rule-based pursuer through the full MAVLink loop
(bridge, loopback UDP, the embedded mock SITL in lockstep, ``speedup="max"``) against the
point-mass mock and the multirotor mock (``swarmcore.multirotor``), on the same seeds.

Per cell (scenario x evader x policy x dynamics): success with its 95 % Wilson interval,
mean capture time of the captures, median closest approach (per engagement, the largest
over the evaders of the closest any pursuer came), share of pursuer-steps whose commanded
tilt is at the tilt limit, the p95 attitude tracking error (angle between the commanded
thrust axis, clamped to the tilt limit as the autopilot clamps it, and the body z axis
after the world step: roll and pitch together) and, on the multirotor, the p95 heading
error (setpoint yaw against heading). All of it is measured on the mock's true state,
every world step of the engagement.

Evaders: ``threat`` (the scenarios' calibrated default) and ``straight`` (a fixed
course, then a hover inside the rim: a non-cooperative intruder), at ``--straight-speed``
(8 m/s, as in the real-autopilot runs of issue 14).

Each engagement appends one JSON line to ``--out`` as it ends, so a run cut short still
summarises (``--summary FILE`` prints the table of an existing file)::

    .venv/bin/python bench/bench_transfer.py --scenarios 3v1-fan --seeds 20 \\
        --out /tmp/transfer.jsonl

Targets (issue 14): on the multirotor the BRNN's success at least 95 % of its point-mass
figure and its capture time within 15 %, the rule-based pursuer within 10 points of its
own, the attitude tracking error p95 under 10 degrees.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import sys
import time
from collections import defaultdict
from pathlib import Path
from typing import Any

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from policy.evaluate import wilson_interval
from policy.learned import shipped_checkpoint
from policy.registry import resolve_policy
from swarmcore.evader import with_evader
from swarmcore.kinematics import thrust_direction
from swarmcore.scenario import Scenario, load_scenario
from swarmctl.embedded import fly_embedded
from swarmctl.engagement import EngagementConfig

#: Commanded tilt within this of the limit counts as at the limit.
AT_LIMIT_RAD = math.radians(0.5)


class Probe:
    """Wraps the mock world's step: the metrics above, from the true state."""

    def __init__(self, sitl: Any) -> None:
        self.sitl = sitl
        self.world = world = sitl.world
        self.tilt_err: list[torch.Tensor] = []
        self.yaw_err: list[torch.Tensor] = []
        self.at_limit = 0
        self.pursuer_steps = 0
        n_e = world.scenario.n_evaders
        self.closest = torch.full((n_e,), math.inf, dtype=torch.float64)
        inner = world.step
        limits = world.p_limits

        def step(action: torch.Tensor) -> Any:
            res = inner(action)
            w = self.world
            a = limits.bounds.clamp(action)
            z_sp = thrust_direction(a[..., 0], a[..., 1])[0]
            dot = (z_sp * w.p_dir[0]).sum(-1).clamp(-1.0, 1.0)
            active = w.p_active[0]
            self.tilt_err.append(torch.acos(dot)[active])
            tilt_cmd = math.pi / 2 - action[0, :, 0]
            self.at_limit += int((tilt_cmd >= limits.tilt_max_rad - AT_LIMIT_RAD)[active].sum())
            self.pursuer_steps += int(active.sum())
            mr = w.multirotor
            if mr is not None and mr.yaw_sp_rad is not None:
                d = torch.remainder(mr.yaw_sp_rad[0] - w.p_yaw[0] + math.pi, 2 * math.pi) - math.pi
                self.yaw_err.append(d.abs()[active])
            dist = torch.linalg.vector_norm(
                w.e_pos[0].unsqueeze(1) - w.p_pos[0].unsqueeze(0), dim=-1
            )
            near = dist.masked_fill(~active.unsqueeze(0), math.inf).min(dim=1).values
            self.closest = torch.minimum(self.closest, near.double())
            return res

        world.step = step

    def figures(self) -> dict[str, float | None]:
        def p95(xs: list[torch.Tensor]) -> float | None:
            if not xs:
                return None
            return math.degrees(float(torch.quantile(torch.cat(xs).double(), 0.95)))

        return {
            "closest_m": float(self.closest.max()),
            "at_limit_share": self.at_limit / max(self.pursuer_steps, 1),
            "att_err_p95_deg": p95(self.tilt_err),
            "yaw_err_p95_deg": p95(self.yaw_err),
            "att_err_samples": float(sum(len(x) for x in self.tilt_err)),
        }


async def fly_one(
    sc: Scenario, policy_name: str, seed: int, dynamics: str, v_top: float | None
) -> dict[str, Any]:
    policy = resolve_policy(policy_name, sc)
    probes: list[Probe] = []
    t0 = time.perf_counter()
    result = await fly_embedded(
        sc,
        policy,
        seed=seed,
        speedup="max",
        dynamics=dynamics,  # type: ignore[arg-type]
        v_top_m_s=v_top if dynamics == "multirotor" else None,
        config=EngagementConfig(discover_timeout_s=10.0, position_timeout_s=10.0),
        on_start=lambda bridge, sitl: probes.append(Probe(sitl)),
    )
    captured = result.outcome == "captured"
    times = [e["captured_at_s"] for e in result.evaders if e.get("captured_at_s") is not None]
    return {
        "scenario": sc.name,
        "evader": sc.evader.strategy,
        "policy": policy_name,
        "dynamics": dynamics,
        "v_top_m_s": v_top,
        "seed": seed,
        "outcome": result.outcome,
        "captured": captured,
        "capture_s": max(times) if captured and times else None,
        "deadline_misses": result.loop.get("deadline_misses"),
        "wall_s": round(time.perf_counter() - t0, 2),
        **probes[0].figures(),
    }


def summarise(rows: list[dict[str, Any]]) -> str:
    cells: dict[tuple[str, str, str, str], list[dict[str, Any]]] = defaultdict(list)
    for r in rows:
        cells[(r["scenario"], r["evader"], r["policy"], r["dynamics"])].append(r)
    lines = [
        "| scenario | evader | policy | dynamics | n | success (95 % CI) | capture time "
        "| closest (median) | at tilt limit | attitude err p95 | heading err p95 "
        "| deadline misses |",
        "|---|---|---|---|---:|---|---:|---:|---:|---:|---:|---:|",
    ]
    for key in sorted(cells):
        rs = cells[key]
        n = len(rs)
        k = sum(r["captured"] for r in rs)
        lo, hi = wilson_interval(k, n)
        ct = [r["capture_s"] for r in rs if r["capture_s"] is not None]
        closest = sorted(r["closest_m"] for r in rs)[n // 2]
        share = sum(r["at_limit_share"] for r in rs) / n
        att = [r["att_err_p95_deg"] for r in rs if r["att_err_p95_deg"] is not None]
        yaw = [r["yaw_err_p95_deg"] for r in rs if r["yaw_err_p95_deg"] is not None]
        misses = sum(r["deadline_misses"] or 0 for r in rs)

        def med(xs: list[float]) -> str:
            return f"{sorted(xs)[len(xs) // 2]:.1f}°" if xs else "—"

        lines.append(
            f"| {key[0]} | {key[1]} | {key[2]} | {key[3]} | {n} "
            f"| {100 * k / n:.0f} % ({100 * lo:.0f}–{100 * hi:.0f}) "
            f"| {sum(ct) / len(ct):.1f} s |" if ct else
            f"| {key[0]} | {key[1]} | {key[2]} | {key[3]} | {n} "
            f"| {100 * k / n:.0f} % ({100 * lo:.0f}–{100 * hi:.0f}) | — |"
        )
        lines[-1] += (
            f" {closest:.1f} m | {100 * share:.1f} % | {med(att)} | {med(yaw)} | {misses} |"
        )
    lines.append("")
    lines.append("attitude / heading err: median over engagements of each one's p95.")
    return "\n".join(lines)


def targets(rows: list[dict[str, Any]]) -> list[str]:
    """The issue's targets, per scenario and evader, from the rows."""
    out = []
    cells: dict[tuple[str, str, str, str], list[dict[str, Any]]] = defaultdict(list)
    for r in rows:
        cells[(r["scenario"], r["evader"], r["policy"], r["dynamics"])].append(r)

    def stat(rs: list[dict[str, Any]]) -> tuple[float, float | None]:
        ct = [r["capture_s"] for r in rs if r["capture_s"] is not None]
        return sum(r["captured"] for r in rs) / len(rs), (sum(ct) / len(ct) if ct else None)

    for (sc, ev, pol, dyn), rs in sorted(cells.items()):
        if dyn != "multirotor" or (sc, ev, pol, "pointmass") not in cells:
            continue
        s_mr, t_mr = stat(rs)
        s_pm, t_pm = stat(cells[(sc, ev, pol, "pointmass")])
        if pol == "heuristic":
            ok = s_mr >= s_pm - 0.10
            out.append(
                f"{sc}/{ev} heuristic: success {100 * s_mr:.0f} % vs {100 * s_pm:.0f} % "
                f"(within 10 points: {'MET' if ok else 'NOT MET'})"
            )
        elif s_pm == 0.0:
            out.append(f"{sc}/{ev} {pol}: no capture on the point mass either (nothing to keep)")
        else:
            ok_s = s_mr >= 0.95 * s_pm
            ok_t = t_mr is not None and t_pm is not None and t_mr <= 1.15 * t_pm
            t_txt = f"{t_mr:.1f} s vs {t_pm:.1f} s" if t_mr and t_pm else "—"
            out.append(
                f"{sc}/{ev} {pol}: success {100 * s_mr:.0f} % vs {100 * s_pm:.0f} % "
                f"(>= 95 %: {'MET' if ok_s else 'NOT MET'}), capture time {t_txt} "
                f"(within 15 %: {'MET' if ok_t else 'NOT MET'})"
            )
        att = [r["att_err_p95_deg"] for r in rs if r["att_err_p95_deg"] is not None]
        if att:
            worst = max(att)
            out.append(
                f"{sc}/{ev} {pol}: attitude err p95 worst engagement {worst:.1f}° "
                f"(< 10°: {'MET' if worst < 10 else 'NOT MET'})"
            )
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenarios", default="3v1-fan,3v1-triangle,5v2")
    ap.add_argument("--evaders", default="threat,straight")
    ap.add_argument(
        "--policies",
        default="shipped",
        help="comma-separated; 'shipped': every shipped checkpoint of the scenario and heuristic",
    )
    ap.add_argument("--dynamics", default="pointmass,multirotor")
    ap.add_argument("--seeds", type=int, default=100, help="seeds per cell")
    ap.add_argument("--seed0", type=int, default=500)
    ap.add_argument("--v-top", type=float, default=None, help="multirotor top speed, m/s")
    ap.add_argument("--straight-speed", type=float, default=8.0)
    ap.add_argument("--out", type=Path, default=Path("/tmp/bench_transfer.jsonl"))
    ap.add_argument("--summary", type=Path, default=None, help="only summarise this file")
    args = ap.parse_args()
    if args.summary is not None:
        rows = [json.loads(x) for x in args.summary.read_text().splitlines() if x.strip()]
        print(summarise(rows))
        print("\n".join(targets(rows)))
        return
    if args.seeds < 1:
        ap.error(f"--seeds must be at least 1, got {args.seeds}")
    torch.set_num_threads(1)
    plan = []
    for name in args.scenarios.split(","):
        base = load_scenario(name.strip())
        policies = args.policies.split(",")
        if args.policies == "shipped":
            policies = [a for a in ("brnn", "maddpg") if shipped_checkpoint(a, base.name)]
            policies.append("heuristic")
        for ev in args.evaders.split(","):
            sc = with_evader(base, ev.strip())
            if ev.strip() == "straight":
                sc = sc.model_copy(update={"evader": sc.evader.model_copy(
                    update={"cruise_speed_m_s": args.straight_speed}
                )})
            plan.append((sc, policies))
    rows: list[dict[str, Any]] = []
    args.out.parent.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    with args.out.open("a", encoding="utf-8") as f:
        # Seed by seed, so a run cut short has every cell at nearly the same count.
        for k in range(args.seeds):
            seed = args.seed0 + k
            for sc, policies in plan:
                for pol in policies:
                    for dyn in args.dynamics.split(","):
                        row = asyncio.run(fly_one(sc, pol, seed, dyn, args.v_top))
                        rows.append(row)
                        f.write(json.dumps(row) + "\n")
                        f.flush()
                        print(
                            f"[{time.perf_counter() - t0:7.0f} s] {sc.name}/{sc.evader.strategy} "
                            f"{pol} {dyn} seed {seed}: {row['outcome']} "
                            f"{row['capture_s'] or ''} (wall {row['wall_s']} s)",
                            file=sys.stderr,
                            flush=True,
                        )
    print(summarise(rows))
    print("\n".join(targets(rows)))


if __name__ == "__main__":
    main()
