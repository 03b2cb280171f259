"""The learned evader's table (issue 12): pursuers x {threat, dash, learned} on the same seeds.

    .venv/bin/python scripts/learned_evader_results.py            # every shipped evader
    .venv/bin/python scripts/learned_evader_results.py --scenario 3v1-fan --episodes 1000

For each scenario with a shipped learned evader (``policy/checkpoints/evader-*``), every
pursuer (rule-based, intercept, MADDPG, BRNN) flies the same ``--episodes`` episodes
(evaluation seed ``--seed``: the same deployments and noise) against the threat evader
against a scripted full-speed dash to the exit (the scenario's ``zigzag`` evader with a 0
degree leg angle: the simplest strategy a learned evader can find; how far the target of a
90 % capture is from what the frozen geometry allows) and against the learned one, through
``policy.evaluate``. Writes
``docs/results/learned-evader/<scenario>.json`` (the figures; ``--scenario`` flies that
one, ``--render`` only re-renders the saved ones) and ``docs/results/learned-evader.md``
(a section for RESULTS.md, from every saved scenario) with the issue's targets:
the rule-based pursuer captures the learned evader at least 30 points less often than
the threat evader, and the BRNN captures it in at least 90 %.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

import torch

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from policy.evader_net import resolve_evader, shipped_evader  # noqa: E402
from policy.evaluate import evaluate  # noqa: E402
from policy.registry import PolicySpecError, resolve_policy  # noqa: E402
from swarmcore import builtin_scenarios, load_scenario  # noqa: E402
from swarmcore.evader import with_dash, with_evader  # noqa: E402

OUT = ROOT / "docs" / "results" / "learned-evader.md"
PARTS = ROOT / "docs" / "results" / "learned-evader"
POLICIES = ("heuristic", "intercept", "maddpg", "brnn")
#: Issue 12's targets.
TARGET_DROP = 0.30
TARGET_BRNN = 0.90


Row = dict[str, Any]


def _cell(r: Row) -> str:
    lo, hi = r["success_ci95"]
    t = r["capture_time_s_mean"]
    ts = "—" if t is None else f"{t:.1f} s"
    return (
        f"{100 * r['success_rate']:.1f} % ({100 * lo:.1f}–{100 * hi:.1f}), {ts}, "
        f"escaped {100 * r['escape_rate']:.1f} %"
    )


#: ``scenario`` with evaders that fly full speed straight to their exits.
dash = with_dash


def fly(name: str, episodes: int, seed: int) -> dict[str, Any]:
    """Every pursuer against the threat, the dash and the learned evader of ``name``; saved."""
    t0 = time.perf_counter()
    base = load_scenario(name)
    learned_sc = with_evader(base, "learned")
    ev = resolve_evader(None, learned_sc)
    rows: dict[str, dict[str, Row]] = {}
    for label, sc in (("threat", base), ("dash", dash(base)), ("learned", learned_sc)):
        pols = []
        for spec in POLICIES:
            try:
                pols.append(resolve_policy(spec, sc))
            except PolicySpecError as exc:
                print(f"{name}: skipping {spec}: {exc}", flush=True)
        flown = ev if label == "learned" else None
        for r in evaluate(sc, pols, episodes=episodes, seed=seed, evader=flown):
            rows.setdefault(r.policy, {})[label] = r.to_json()
        print(f"{name} vs {label}: done", flush=True)
    part = {
        "scenario": name,
        "episodes": episodes,
        "seed": seed,
        "training": ev.meta.get("training", {}),
        "rows": rows,
        "wall_s": round(time.perf_counter() - t0, 1),
    }
    PARTS.mkdir(parents=True, exist_ok=True)
    (PARTS / f"{name}.json").write_text(json.dumps(part, indent=1) + "\n", encoding="utf-8")
    return part


def scenario_table(part: dict[str, Any]) -> list[str]:
    name, training, rows = part["scenario"], part["training"], part["rows"]
    lines = [
        f"### {name}",
        "",
        f"{part['episodes']} episodes per cell, seed {part['seed']}; cell: pursuit success "
        "(95 % Wilson interval), mean capture time of the captured, escapes. Learned evader: "
        f"`policy/checkpoints/evader-{name}.safetensors` ({training.get('stage', '?')}, "
        f"{training.get('generations', '?')} generations, {training.get('wall_s', '?')} s, "
        f"pool {', '.join(training.get('pool', [])) or '?'}). Flown in {part['wall_s']:.0f} s.",
        "",
        "| pursuer | threat evader | dash to the exit | learned evader | change (learned) |",
        "|---|---|---|---|---|",
    ]
    for pol, cells in rows.items():
        th, le = cells["threat"], cells["learned"]
        da = _cell(cells["dash"]) if "dash" in cells else "not flown"
        drop = 100 * (le["success_rate"] - th["success_rate"])
        lines.append(f"| {pol} | {_cell(th)} | {da} | {_cell(le)} | {drop:+.1f} points |")
    lines.append("")
    h, b = rows.get("heuristic"), rows.get("brnn")
    if h is not None:
        th, le = h["threat"]["success_rate"], h["learned"]["success_rate"]
        ok = "met" if th - le >= TARGET_DROP else "**not met**"
        lines.append(
            f"- Rule-based pursuer: {100 * th:.1f} % against the threat evader, "
            f"{100 * le:.1f} % against the learned one: {100 * (th - le):.1f} points less "
            f"(target >= {100 * TARGET_DROP:.0f}): {ok}."
        )
    if b is not None:
        s = b["learned"]["success_rate"]
        ok = "met" if s >= TARGET_BRNN else "**not met**"
        lines.append(
            f"- BRNN against the learned evader: {100 * s:.1f} % "
            f"(target >= {100 * TARGET_BRNN:.0f} %): {ok}."
        )
    best = (
        max((c["dash"]["success_rate"], p) for p, c in rows.items() if "dash" in c)
        if any("dash" in c for c in rows.values())
        else None
    )
    if best is not None:
        lines.append(
            f"- Against the scripted dash, which ignores the pursuers, the best pursuer "
            f"({best[1]}) captures {100 * best[0]:.1f} %: "
            + (
                "a learned evader need only find the dash to keep every pursuer here under "
                f"the {100 * TARGET_BRNN:.0f} % target."
                if best[0] < TARGET_BRNN
                else f"the geometry leaves room for the {100 * TARGET_BRNN:.0f} % target."
            )
        )
    lines.append("")
    return lines


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--scenario", action="append", help="default: every shipped evader's")
    ap.add_argument("--episodes", type=int, default=1000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=OUT)
    ap.add_argument("--render", action="store_true", help="only re-render the saved figures")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    todo = (
        []
        if args.render
        else args.scenario or [n for n in builtin_scenarios() if shipped_evader(n) is not None]
    )
    for name in todo:
        fly(name, args.episodes, args.seed)
    lines = [
        "## The learned evader",
        "",
        "An evader network (`policy/evader_net.py`, observation `evader-obs-v1` in "
        "`swarmcore/evader.py`) trained by ES as the best response to a pool of the shipped "
        "pursuers (`scripts/train_evader.py`: one round of the co-evolution; `--rounds N` "
        "alternates with BRNN fine-tuning against the evader pool). It flies under the "
        "scripted evaders' limits (velocity command at most the scenario's evader "
        "`v_max_m_s`, the same velocity loop and point mass). Every pursuer meets the same "
        "episodes against each evader; the dash (the scenario's zigzag evader with a 0 degree "
        "leg angle: full speed straight to its exit, whatever the pursuers do) is the "
        "reference of what the frozen geometry lets the simplest evader do. Regenerate: "
        "`.venv/bin/python scripts/learned_evader_results.py`.",
        "",
    ]
    parts = [json.loads(p.read_text(encoding="utf-8")) for p in sorted(PARTS.glob("*.json"))]
    for part in parts:
        lines += scenario_table(part)
    if not parts:
        lines.append("No learned evader is flown yet.\n")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text("\n".join(lines) + "\n", encoding="utf-8")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
