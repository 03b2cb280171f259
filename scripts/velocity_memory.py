"""Would a memory of the evader's velocity help against the zigzag evader? (issue 12)

    .venv/bin/python scripts/velocity_memory.py                       # 5v2 and 3v1-triangle
    .venv/bin/python scripts/velocity_memory.py --scenario 5v2 --episodes 1000

A BRNN without a velocity memory sees each evader's velocity of this step only
(``policy.obs``), and against the zigzag evader on 5v2 it captured less often than the
rule-based pursuers (53.5 %; the 5v2 and 3v1-triangle BRNNs now ship with the memory this
script argued for, ``policy/memory.py``). The diagnostic, run before that retraining: lead
pursuit (``policy.heuristic.InterceptPursuer``) fed an exponential moving average of
each evader's observed velocity (time constant ``tau``; a zigzag leg lasts
``zigzag_period_s``, 8 s in the built-in scenarios) instead of the instantaneous one, with
its time-to-go horizon of 8 s or 16 s, against the zigzag and the threat evaders, on the
matrix's episodes (``policy.evaluate``, evaluation seed ``--seed``; the plain intercept
and rule-based rows are the matrix's cells). Prints a Markdown table; nothing here ships.
"""

from __future__ import annotations

import argparse
import math
import sys
from dataclasses import replace
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from policy.base import Policy  # noqa: E402
from policy.evaluate import evaluate  # noqa: E402
from policy.heuristic import HeuristicPursuer, InterceptPursuer  # noqa: E402
from swarmcore import load_scenario  # noqa: E402
from swarmcore.evader import with_evader  # noqa: E402
from swarmcore.scenario import Scenario  # noqa: E402
from swarmcore.world import TeamState  # noqa: E402

#: (tau_s, horizon_s) of the memory variants flown.
VARIANTS = ((2.0, 8.0), (4.0, 8.0), (8.0, 8.0), (8.0, 16.0))


class MemoryIntercept:
    """Lead pursuit on a moving average of each evader's observed velocity.

    The average restarts whenever every episode of the batch is at ``t_s`` 0 (an
    evaluation chunk's start: its episodes fly in lockstep)."""

    def __init__(self, scenario: Scenario, tau_s: float, horizon_s: float = 8.0) -> None:
        if not (tau_s > 0 and horizon_s > 0):
            raise ValueError(f"tau_s {tau_s} and horizon_s {horizon_s} must be positive")
        self.inner = InterceptPursuer(scenario, horizon_s=horizon_s)
        self.alpha = 1.0 - math.exp(-scenario.timing.dt_s / tau_s)
        self.name = f"intercept, memory {tau_s:g} s, horizon {horizon_s:g} s"
        self.avg: torch.Tensor | None = None

    def act(self, state: TeamState) -> torch.Tensor:
        if self.avg is None or self.avg.shape != state.e_vel.shape or bool((state.t_s == 0).all()):
            self.avg = state.e_vel.clone()
        else:
            self.avg = self.avg + self.alpha * (state.e_vel - self.avg)
        return self.inner.act(replace(state, e_vel=self.avg))


def table(scenario_names: list[str], episodes: int, seed: int) -> str:
    lines = [
        f"{episodes} episodes per cell, evaluation seed {seed}; success, mean capture time.",
        "",
        "| scenario | pursuer | zigzag | threat |",
        "|---|---|---|---|",
    ]
    for name in scenario_names:
        cells: dict[str, list[str]] = {}
        for evader in ("zigzag", "threat"):
            sc = with_evader(load_scenario(name), evader)
            pols: list[Policy] = [HeuristicPursuer(sc), InterceptPursuer(sc)]
            pols += [MemoryIntercept(sc, tau, h) for tau, h in VARIANTS]
            for r in evaluate(sc, pols, episodes=episodes, seed=seed):
                mean = r.capture_time_s_mean  # None: nothing captured
                t = "—" if mean is None or math.isnan(mean) else f"{mean:.1f} s"
                cells.setdefault(r.policy, []).append(f"{100 * r.success_rate:.1f} %, {t}")
        lines += [f"| {name} | {p} | {z} | {th} |" for p, (z, th) in cells.items()]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenario", action="append", help="repeatable (default: 5v2, 3v1-triangle)")
    ap.add_argument("--episodes", type=int, default=200)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    if args.episodes < 1:
        ap.error(f"--episodes {args.episodes}: at least 1")
    torch.set_num_threads(1)
    print(table(args.scenario or ["5v2", "3v1-triangle"], args.episodes, args.seed))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
