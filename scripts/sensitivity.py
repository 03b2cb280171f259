"""The paper's §4.4 sensitivity study (Tables 7 and 8) at a budget that fits this machine.

BRNN on 3v1-fan: learning rate in {3e-4, 1e-3, 3e-3} at γ = 0.95, and γ in
{0.90, 0.95, 0.99} at lr = 1e-3 (the shared point is trained once), each with the same
episode budget, two runs at a time; then every run's best probed actor is evaluated on
the same seeded episodes through ``policy.evaluate`` and the table is written to
``docs/sensitivity.md`` (``scripts/make_results.py`` includes it in RESULTS.md).

Usage: ``.venv/bin/python scripts/sensitivity.py [--episodes 500] [--eval-episodes 500]``
"""

from __future__ import annotations

import argparse
import subprocess
import sys
from pathlib import Path

import torch

from policy.evaluate import evaluate
from policy.learned import load_policy
from swarmcore import load_scenario

ROOT = Path(__file__).resolve().parent.parent
POINTS = [(3e-4, 0.95), (1e-3, 0.95), (3e-3, 0.95), (1e-3, 0.90), (1e-3, 0.99)]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--episodes", type=int, default=500, help="training episodes per run")
    ap.add_argument("--eval-episodes", type=int, default=500)
    ap.add_argument("--runs", type=Path, default=ROOT / "runs" / "sensitivity")
    args = ap.parse_args()
    swarmctl = str(Path(sys.executable).parent / "swarmctl")
    todo = []
    for lr, gamma in POINTS:
        out = args.runs / f"lr{lr:g}-g{gamma:g}"
        if not (out / "best.safetensors").exists():
            todo.append((lr, gamma, out))
    for k in range(0, len(todo), 2):
        procs = []
        for lr, gamma, out in todo[k:k + 2]:
            cmd = [swarmctl, "train", "--scenario", "3v1-fan", "--algo", "brnn", "--demo",
                   "heuristic", "--episodes", str(args.episodes), "--lr", str(lr), "--gamma",
                   str(gamma), "--seed", "0", "--out", str(out), "--quiet"]
            procs.append(subprocess.Popen(cmd))
        for p in procs:
            if p.wait() != 0:
                raise SystemExit(f"a sensitivity run failed: {p.args}")
    torch.set_num_threads(1)
    sc = load_scenario("3v1-fan")
    rows = []
    for lr, gamma in POINTS:
        path = args.runs / f"lr{lr:g}-g{gamma:g}" / "best.safetensors"
        pol = load_policy(path, sc, name=f"lr {lr:g}, γ {gamma:g}")
        (r,) = evaluate(sc, [pol], episodes=args.eval_episodes, seed=0)
        lo, hi = r.success_ci95
        ct = "—" if r.capture_time_s_mean is None else f"{r.capture_time_s_mean:.1f} s"
        rows.append(f"| {lr:g} | {gamma:g} | {100 * r.success_rate:.1f} % "
                    f"({100 * lo:.1f}–{100 * hi:.1f}) | {ct} |")
        print(rows[-1], flush=True)
    text = [
        f"BRNN on 3v1-fan, {args.episodes} training episodes per run (demonstrations, "
        f"behaviour cloning and DDPG as in the main runs), best probed actor evaluated on "
        f"{args.eval_episodes} episodes (seed 0). The paper's Tables 7 and 8 are missing "
        "from its text; it reports lr 1e-3 and γ 0.95 as best.",
        "",
        "| lr | γ | success (95 % CI) | capture time |",
        "|---:|---:|---|---:|",
        *rows,
    ]
    (ROOT / "docs" / "sensitivity.md").write_text("\n".join(text) + "\n", encoding="utf-8")
    print("wrote docs/sensitivity.md")


if __name__ == "__main__":
    main()
