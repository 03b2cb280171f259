"""When the pursuer is lost (issue 12): team-loss success against the time of the loss.

    .venv/bin/python scripts/team_loss_results.py                  # 5v2, 200 episodes
    .venv/bin/python scripts/team_loss_results.py --scenario 5v2 --episodes 1000
    .venv/bin/python scripts/team_loss_results.py --render         # re-render the saved

The robustness matrix has one team-loss column (one random pursuer out from 10 s). This
table asks what that column measures: every pursuer (rule-based, intercept, MADDPG, BRNN)
flies the same episodes (evaluation seed ``--seed``) with one random pursuer out from 0,
10, 30 and 50 s, and on the same scenario with one pursuer fewer from the start (its
deployment spread evenly over the smaller team; MADDPG cannot fly it: one network per
agent). A loss from 0 s and the smaller team differ only in the deployment: the lost
pursuer's hole in the encirclement against an even spread. Writes
``docs/results/team-loss/<scenario>.json`` and ``docs/results/team-loss.md``, which
``scripts/make_results.py`` puts into RESULTS.md after the robustness matrix.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
import time
from pathlib import Path
from typing import Any

import torch

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "scripts"))  # robustness: the matrix's cell format

from robustness import fmt_cell  # noqa: E402

from policy.errors import CheckpointError  # noqa: E402
from policy.evaluate import evaluate  # noqa: E402
from policy.learned import load_policy, shipped_checkpoint  # noqa: E402
from policy.registry import PolicySpecError, resolve_policy  # noqa: E402
from swarmcore import load_scenario  # noqa: E402
from swarmcore.scenario import Scenario  # noqa: E402
from swarmcore.team_loss import TeamLoss  # noqa: E402

OUT = ROOT / "docs" / "results" / "team-loss.md"
PARTS = ROOT / "docs" / "results" / "team-loss"
POLICIES = ("heuristic", "intercept", "maddpg", "brnn")
#: When the one pursuer leaves the team [s from the start].
LOSS_AT_S = (0.0, 10.0, 30.0, 50.0)
SMALLER = "smaller"  # the column of the team one pursuer smaller from the start
Row = dict[str, Any]


def smaller_team(scenario: Scenario) -> Scenario:
    """``scenario`` with one pursuer fewer, nothing else changed (the deployment spreads
    the smaller team evenly, as it spreads any team)."""
    data = scenario.model_dump()
    n = data["teams"]["pursuers"]
    if n < 2:
        raise ValueError(f"{scenario.name} has {n} pursuer: no smaller team to fly")
    data["teams"]["pursuers"] = n - 1
    # "5v2" -> "4v2", "3v1-triangle" -> "2v1-triangle"; any other name gets the team size.
    name, k = re.subn(r"^\d+v", f"{n - 1}v", scenario.name)
    data["name"] = name if k else f"{scenario.name} ({n - 1} pursuers)"
    return Scenario.model_validate(data)


def _policies(sc: Scenario, source: str) -> list[Any]:
    """Every pursuer of :data:`POLICIES` that can fly ``sc``, the learned ones from the
    checkpoints shipped for ``source`` (the smaller team's too)."""
    out: list[Any] = []
    for spec in POLICIES:
        try:
            if spec in ("heuristic", "intercept"):
                out.append(resolve_policy(spec, sc))
                continue
            ckpt = shipped_checkpoint(spec, source)
            if ckpt is None:
                raise PolicySpecError(f"no {spec} checkpoint is shipped for {source}")
            out.append(load_policy(ckpt, sc, name=spec))
        except (PolicySpecError, CheckpointError) as exc:
            print(f"{sc.name}: skipping {spec}: {exc}", flush=True)
    return out


def fly(name: str, episodes: int, seed: int) -> dict[str, Any]:
    """Every pursuer in every column of ``name``; saved."""
    t0 = time.perf_counter()
    base = load_scenario(name)
    cols: dict[str, list[Row]] = {}
    for at_s in LOSS_AT_S:
        loss = TeamLoss(count=1, at_s=at_s)
        res = evaluate(base, _policies(base, name), episodes=episodes, seed=seed, team_loss=loss)
        cols[f"{at_s:g}"] = [r.to_json() for r in res]
        print(f"{name}: one lost from {at_s:g} s: done", flush=True)
    small = smaller_team(base)
    res = evaluate(small, _policies(small, name), episodes=episodes, seed=seed)
    cols[SMALLER] = [r.to_json() for r in res]
    print(f"{name}: {small.name} from the start: done", flush=True)
    part = {
        "scenario": name,
        "smaller": small.name,
        "episodes": episodes,
        "seed": seed,
        "columns": cols,
        "wall_s": round(time.perf_counter() - t0, 1),
    }
    PARTS.mkdir(parents=True, exist_ok=True)
    (PARTS / f"{name}.json").write_text(json.dumps(part, indent=1) + "\n", encoding="utf-8")
    return part


def _cell(r: Row | None) -> str:
    return "cannot fly it (fixed team size)" if r is None else fmt_cell(r)


def scenario_table(part: dict[str, Any]) -> list[str]:
    cols = part["columns"]
    by = {c: {str(r["policy"]): r for r in rows} for c, rows in cols.items()}
    losses = [c for c in cols if c != SMALLER]
    lines = [
        f"### {part['scenario']}: one pursuer lost, by when",
        "",
        f"{part['episodes']} episodes per cell, seed {part['seed']}; cell: success (95 % "
        f"interval), mean capture time. `{part['smaller']}`: the scenario with one pursuer "
        f"fewer from the start, spread evenly. Flown in {part['wall_s']:.0f} s.",
        "",
        "| policy | "
        + " | ".join(f"one lost from {c} s" for c in losses)
        + f" | {part['smaller']} from the start |",
        "|---|" + "---|" * (len(losses) + 1),
    ]
    for pol in by[losses[0]]:
        cells = [_cell(by[c].get(pol)) for c in losses]
        cells.append(_cell(by[SMALLER].get(pol)))
        lines.append(f"| {pol} | " + " | ".join(cells) + " |")
    lines.append("")
    b0, bs = by["0"].get("brnn"), by[SMALLER].get("brnn")
    if b0 is not None and bs is not None:
        lines.append(
            f"- BRNN: {100 * bs['success_rate']:.1f} % with {part['smaller']} from an even "
            f"deployment, {100 * b0['success_rate']:.1f} % with the same team from the "
            "encirclement's deployment less one pursuer: the same team size; what differs "
            "is the hole the lost pursuer leaves."
        )
        lines.append("")
    return lines


def render(out: Path) -> None:
    lines = [
        "## When the pursuer is lost",
        "",
        "The team-loss column of the matrix above (one random pursuer out from 10 s) against "
        "the time of the loss, and against a team one pursuer smaller from the start. "
        "Regenerate: `.venv/bin/python scripts/team_loss_results.py`.",
        "",
    ]
    parts = [json.loads(p.read_text(encoding="utf-8")) for p in sorted(PARTS.glob("*.json"))]
    for part in parts:
        lines += scenario_table(part)
    if not parts:
        lines.append("Not flown yet.\n")
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text("\n".join(lines) + "\n", encoding="utf-8")
    print(f"wrote {out}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--scenario", action="append", help="default: 5v2")
    ap.add_argument("--episodes", type=int, default=200)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=OUT)
    ap.add_argument("--render", action="store_true", help="only re-render the saved figures")
    args = ap.parse_args(argv)
    if args.episodes < 1:
        ap.error(f"--episodes {args.episodes}: at least 1")
    torch.set_num_threads(1)
    for name in [] if args.render else args.scenario or ["5v2"]:
        fly(name, args.episodes, args.seed)
    render(args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
