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

``--autopilot ardupilot`` flies the mock's ArduPilot profile (streams on request, the
2025 parameter names) instead of PX4's.

``--in-process`` flies the same cells in the world model itself (``BatchedWorld``, the
loop of ``policy.evaluate``: the same seeds give ``swarmctl eval``'s figures), all seeds of
a cell in one batch: hundreds of episodes in minutes where the MAVLink loop takes about
ten seconds an engagement. It measures the same tracking figures from the world's state,
and the pursuers' speed (median and p95 of the steps flown) to show what drag costs.
Policy ``heuristic-p`` is the rule-based pursuer's plain P velocity loop
(``HeuristicPursuer(drag_ff=False)``, before its drag feed-forward).
A policy named ``NAME+drag-ff`` flies NAME with the bridge's drag compensation
(``swarmctl engage --drag-ff``, :mod:`policy.drag_comp`; in the world model the
:class:`~policy.drag_comp.DragCompensated` wrapper), e.g. ``--policies brnn,brnn+drag-ff``.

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

from policy.base import Policy
from policy.drag_comp import DRAG_FF_SUFFIX, DragCompensated
from policy.evaluate import wilson_interval
from policy.heuristic import HeuristicPursuer
from policy.learned import shipped_checkpoint
from policy.registry import resolve_policy
from swarmcore.evader import with_evader
from swarmcore.kinematics import thrust_direction
from swarmcore.scenario import Scenario, load_scenario
from swarmcore.world import BatchedWorld, Outcome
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


def policy_of(name: str, sc: Scenario) -> Policy:
    """``name`` resolved; ``NAME+drag-ff`` flies NAME with the bridge's drag compensation
    (``--drag-ff``; in the world model :class:`~policy.drag_comp.DragCompensated`)."""
    if name.endswith(DRAG_FF_SUFFIX):
        return DragCompensated(policy_of(name.removesuffix(DRAG_FF_SUFFIX), sc), sc)
    if name == "heuristic-p":
        pol = HeuristicPursuer(sc, drag_ff=False)
        pol.name = "heuristic-p"
        return pol
    return resolve_policy(name, sc)


async def fly_one(
    sc: Scenario,
    policy_name: str,
    seed: int,
    dynamics: str,
    v_top: float | None,
    autopilot: str = "px4",
) -> dict[str, Any]:
    drag_ff = policy_name.endswith(DRAG_FF_SUFFIX)
    policy = policy_of(policy_name.removesuffix(DRAG_FF_SUFFIX), sc)  # the bridge compensates
    probes: list[Probe] = []
    t0 = time.perf_counter()
    result = await fly_embedded(
        sc,
        policy,
        seed=seed,
        speedup="max",
        autopilot=autopilot,  # type: ignore[arg-type]
        dynamics=dynamics,  # type: ignore[arg-type]
        v_top_m_s=v_top if dynamics == "multirotor" else None,
        config=EngagementConfig(discover_timeout_s=10.0, position_timeout_s=10.0),
        on_start=lambda bridge, sitl: probes.append(Probe(sitl)),
        drag_ff=drag_ff,
    )
    captured = result.outcome == "captured"
    times = [e["captured_at_s"] for e in result.evaders if e.get("captured_at_s") is not None]
    return {
        "scenario": sc.name,
        "evader": sc.evader.strategy,
        "policy": policy_name,
        "dynamics": dynamics,
        "v_top_m_s": v_top,
        "autopilot": autopilot,
        "seed": seed,
        "outcome": result.outcome,
        "captured": captured,
        "capture_s": max(times) if captured and times else None,
        "deadline_misses": result.loop.get("deadline_misses"),
        "wall_s": round(time.perf_counter() - t0, 2),
        **probes[0].figures(),
    }


def fly_batch(
    sc: Scenario, policy_name: str, episodes: int, seed: int, dynamics: str
) -> list[dict[str, Any]]:
    """``episodes`` episodes of one cell in the world model, one batch: rows as
    :func:`fly_one`'s (``policy.evaluate``'s loop, so its seeds and figures)."""
    policy = policy_of(policy_name, sc)
    t0 = time.perf_counter()
    world = BatchedWorld(sc, episodes, seed=seed, dynamics=dynamics)
    limits = world.p_limits
    b = episodes
    errs: list[torch.Tensor] = []
    tilts: list[torch.Tensor] = []
    speeds: list[torch.Tensor] = []
    masks: list[torch.Tensor] = []
    at_limit = torch.zeros(b)
    closest = torch.full((b, sc.n_evaders), math.inf)
    with torch.inference_mode():
        for _ in range(world.max_steps):
            flying = world.running.view(-1, 1) & world.p_active  # (B, Np) before the step
            action = policy.act(world.observed_state())
            world.step(action)
            a = limits.bounds.clamp(action)
            z_sp = thrust_direction(a[..., 0], a[..., 1])
            errs.append(torch.acos((z_sp * world.p_dir).sum(-1).clamp(-1.0, 1.0)))
            tilt_cmd = math.pi / 2 - a[..., 0]
            at_limit += ((tilt_cmd >= limits.tilt_max_rad - AT_LIMIT_RAD) & flying).sum(1)
            tilts.append(tilt_cmd)
            speeds.append(torch.linalg.vector_norm(world.p_vel, dim=-1))
            masks.append(flying)
            dist = torch.linalg.vector_norm(
                world.e_pos.unsqueeze(2) - world.p_pos.unsqueeze(1), dim=-1
            )
            near = dist.masked_fill(~flying.unsqueeze(1), math.inf).min(dim=2).values
            closest = torch.minimum(closest, near)
            if not bool(world.running.any()):
                break
    err_t, speed_t, mask_t = torch.stack(errs), torch.stack(speeds), torch.stack(masks)
    tilt_t = torch.stack(tilts)
    steps = mask_t.sum((0, 2))
    outcome = world.outcome
    t_cap = world.capture_time_s()
    wall = time.perf_counter() - t0
    rows = []
    for i in range(b):
        te = err_t[:, i][mask_t[:, i]].double()
        sp = speed_t[:, i][mask_t[:, i]].double()
        tc = tilt_t[:, i][mask_t[:, i]].double()
        captured = int(outcome[i]) == int(Outcome.CAPTURED)
        rows.append(
            {
                "scenario": sc.name,
                "evader": sc.evader.strategy,
                "policy": policy_name,
                "dynamics": dynamics,
                "v_top_m_s": None,
                "autopilot": "in-process",
                "seed": seed,
                "episode": i,
                "outcome": Outcome(int(outcome[i])).name.lower(),
                "captured": captured,
                "capture_s": float(t_cap[i]) if captured else None,
                "deadline_misses": None,
                "wall_s": round(wall / b, 3),
                "closest_m": float(closest[i].max()),
                "at_limit_share": float(at_limit[i] / steps[i].clamp_min(1)),
                "att_err_p95_deg": math.degrees(float(torch.quantile(te, 0.95))),
                "yaw_err_p95_deg": None,
                "att_err_samples": float(te.numel()),
                "speed_median_m_s": float(sp.median()),
                "speed_p95_m_s": float(torch.quantile(sp, 0.95)),
                "tilt_cmd_median_deg": math.degrees(float(tc.median())),
            }
        )
    return rows


def summarise(rows: list[dict[str, Any]]) -> str:
    cells: dict[tuple[str, str, str, str], list[dict[str, Any]]] = defaultdict(list)
    for r in rows:
        cells[(r["scenario"], r["evader"], r["policy"], r["dynamics"])].append(r)
    extra = any(r.get("speed_median_m_s") is not None for r in rows)
    lines = [
        "| scenario | evader | policy | dynamics | n | success (95 % CI) | capture time "
        "| closest (median) | at tilt limit | attitude err p95 | heading err p95 "
        "| deadline misses |"
        + (" speed median / p95 | commanded tilt | attitude err p95, p95 |" if extra else ""),
        "|---|---|---|---|---:|---|---:|---:|---:|---:|---:|---:|"
        + ("---:|---:|---:|" if extra else ""),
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
            f"| {sum(ct) / len(ct):.1f} s |"
            if ct
            else f"| {key[0]} | {key[1]} | {key[2]} | {key[3]} | {n} "
            f"| {100 * k / n:.0f} % ({100 * lo:.0f}–{100 * hi:.0f}) | — |"
        )
        lines[-1] += (
            f" {closest:.1f} m | {100 * share:.1f} % | {med(att)} | {med(yaw)} | {misses} |"
        )
        sp = [r["speed_median_m_s"] for r in rs if r.get("speed_median_m_s") is not None]
        if sp:
            p95s = [r["speed_p95_m_s"] for r in rs]
            tilt = sorted(r.get("tilt_cmd_median_deg", math.nan) for r in rs)
            lines[-1] += (
                f" {sorted(sp)[n // 2]:.1f} / {sorted(p95s)[n // 2]:.1f} m/s |"
                f" {tilt[n // 2]:.1f}° |"
                f" {sorted(att)[int(0.95 * (len(att) - 1))]:.1f}° |"
            )
    lines.append("")
    lines.append("attitude / heading err: median over engagements of each one's p95.")
    if extra:
        lines.append(
            "in-process rows add: pursuer speed (median over episodes of each one's median /"
            " p95), commanded tilt (median over episodes of each one's median) and the p95"
            " over episodes of each one's attitude err p95."
        )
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
        if pol.startswith("heuristic"):
            ok = s_mr >= s_pm - 0.10
            out.append(
                f"{sc}/{ev} {pol}: success {100 * s_mr:.0f} % vs {100 * s_pm:.0f} % "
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
        help="comma-separated; 'shipped': every shipped checkpoint of the scenario and "
        "heuristic; NAME+drag-ff: NAME with the bridge's drag compensation (--drag-ff)",
    )
    ap.add_argument("--dynamics", default="pointmass,multirotor")
    ap.add_argument("--seeds", type=int, default=100, help="seeds per cell")
    ap.add_argument("--seed0", type=int, default=500)
    ap.add_argument("--v-top", type=float, default=None, help="multirotor top speed, m/s")
    ap.add_argument("--straight-speed", type=float, default=8.0)
    ap.add_argument("--autopilot", choices=("px4", "ardupilot"), default="px4")
    ap.add_argument(
        "--in-process",
        action="store_true",
        help="fly the world model (BatchedWorld), --seeds episodes per cell in one batch "
        "from seed --seed0, instead of the MAVLink loop",
    )
    ap.add_argument("--out", type=Path, default=Path("/tmp/bench_transfer.jsonl"))
    ap.add_argument("--summary", type=Path, default=None, help="only summarise this file")
    args = ap.parse_args()
    if args.summary is not None:
        rows: list[dict[str, Any]] = [
            json.loads(x) for x in args.summary.read_text().splitlines() if x.strip()
        ]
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
                sc = sc.model_copy(
                    update={
                        "evader": sc.evader.model_copy(
                            update={"cruise_speed_m_s": args.straight_speed}
                        )
                    }
                )
            plan.append((sc, policies))
    rows = []
    args.out.parent.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    if args.in_process:
        with args.out.open("a", encoding="utf-8") as f:
            for sc, policies in plan:
                for pol in policies:
                    for dyn in args.dynamics.split(","):
                        cell = fly_batch(sc, pol, args.seeds, args.seed0, dyn)
                        rows.extend(cell)
                        f.writelines(json.dumps(r) + "\n" for r in cell)
                        f.flush()
                        k = sum(r["captured"] for r in cell)
                        print(
                            f"[{time.perf_counter() - t0:7.0f} s] {sc.name}/"
                            f"{sc.evader.strategy} {pol} {dyn}: {k}/{len(cell)} captured",
                            file=sys.stderr,
                            flush=True,
                        )
        print(summarise(rows))
        print("\n".join(targets(rows)))
        return
    with args.out.open("a", encoding="utf-8") as f:
        # Seed by seed, so a run cut short has every cell at nearly the same count.
        for k in range(args.seeds):
            seed = args.seed0 + k
            for sc, policies in plan:
                for pol in policies:
                    for dyn in args.dynamics.split(","):
                        row = asyncio.run(fly_one(sc, pol, seed, dyn, args.v_top, args.autopilot))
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
