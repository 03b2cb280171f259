"""The training pipeline's wall time (issue 12), from what its runs recorded.

    .venv/bin/python bench/bench_pipeline.py            # from docs/training/*.csv
    .venv/bin/python bench/bench_pipeline.py --smoke    # and the whole graph, tiny budgets

Every stage of ``scripts/train_policies.mk`` that shipped a checkpoint left its metrics in
``docs/training/<algo>-<stage>.csv``, whose last row's ``wall_s`` is that run's wall time
(at the load of the session that ran it). From them: the pipeline in lock step (both
algorithms' stage at once, the next pair when the longer ends: ``train_policies.sh``
before the graph), and the graph's lower bound on two cores (the longer of half the work
and the longest chain). 3v1-fan's stage 1 (two seeds per algorithm) kept no metrics and is
not in the sums. ``--smoke`` also times ``make -j2 SMOKE=1`` of the whole graph in a
temporary directory: every stage and command, budgets tiny (what the graph itself costs:
process starts, imports, probes).
"""

from __future__ import annotations

import argparse
import csv
import subprocess
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
TRAINING = ROOT / "docs" / "training"
#: Per algorithm, the stages in the order of their chains (stage 1 of 3v1-fan not kept).
STAGES = ("3v1-fan", "3v1-fan-es", "3v1-triangle", "3v1-triangle-es", "5v2", "5v2-es")
#: BRNN only: 3v1-fan's stage 4, two runs after its ES stage.
EVADER_STAGES = ("3v1-fan-evaders-es", "3v1-fan-evaders2-es")
#: What each file's run is (the pipeline ships 3v1-fan's stage 2 metrics as 3v1-fan.csv).
LABELS = {"3v1-fan": "3v1-fan stage 2", "5v2": "5v2 DAgger"}
CHAINS = (("3v1-fan", "3v1-fan-es"), ("3v1-triangle", "3v1-triangle-es"), ("5v2", "5v2-es"))


def wall_s(name: str) -> float:
    with open(TRAINING / f"{name}.csv", encoding="utf-8") as f:
        rows = list(csv.DictReader(f))
    if not rows:
        raise SystemExit(f"docs/training/{name}.csv has no rows")
    return float(rows[-1]["wall_s"])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--smoke", action="store_true", help="also time the graph with SMOKE=1")
    args = ap.parse_args()
    w = {a: {s: wall_s(f"{a}-{s}") for s in STAGES} for a in ("brnn", "maddpg")}
    ev = sum(wall_s(f"brnn-{s}") for s in EVADER_STAGES)
    print(f"{'stage':<18} {'brnn':>9} {'maddpg':>9}   (recorded wall, minutes)")
    for s in STAGES:
        label = LABELS.get(s, s)
        print(f"{label:<18} {w['brnn'][s] / 60:>9.1f} {w['maddpg'][s] / 60:>9.1f}")
    print(f"{'3v1-fan evaders':<18} {ev / 60:>9.1f} {'-':>9}")
    lock = sum(max(w["brnn"][s], w["maddpg"][s]) for s in STAGES) + ev
    work = sum(sum(v.values()) for v in w.values()) + ev
    chains = [
        sum(w[a][s] for s in c) + (ev if (a, c[0]) == ("brnn", "3v1-fan") else 0)
        for a in w
        for c in CHAINS
    ]
    print(
        f"lock step: {lock / 60:.0f} min; as a graph on 2 cores: at least "
        f"{max(work / 2, max(chains)) / 60:.0f} min (work {work / 60:.0f} min, longest chain "
        f"{max(chains) / 60:.0f} min); each without 3v1-fan's stage 1"
    )
    if args.smoke:
        with tempfile.TemporaryDirectory() as tmp:
            t0 = time.perf_counter()
            subprocess.run(
                ["make", "-s", "-f", "scripts/train_policies.mk", "-j2", f"RUNS={tmp}", "SMOKE=1"],
                cwd=ROOT,
                check=True,
                stdout=subprocess.DEVNULL,
            )
            n = len(list(Path(tmp).glob("*/best.safetensors")))
            print(f"the graph with SMOKE=1: {n} stages in {time.perf_counter() - t0:.0f} s wall")


if __name__ == "__main__":
    main()
