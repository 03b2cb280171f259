"""Is every saved table the shipped checkpoints'? (``make check-results``)

Every figure of RESULTS.md comes from a part saved under ``docs/results/``: the paper's
tables (``<scenario>.json``, ``scripts/make_results.py``), the robustness matrix and the
transfer table (``robustness/*.json``, ``scripts/robustness.py``), team loss by time
(``team-loss/*.json``, ``scripts/team_loss_results.py``) and the learned evader
(``learned-evader/*.json``, ``scripts/learned_evader_results.py``). Each row of a learned
policy records the sha256 of the checkpoint it was flown with (``policy.evaluate``'s
``checkpoint_sha256``; a learned evader's ``evader_sha256``). This script, without
flying anything, compares them with the checkpoints shipped now: a row flown with
another checkpoint, or that records none, is stale, and the script says which part to
re-fly and exits 1.

    .venv/bin/python scripts/check_results.py

The checkpoint a row must have flown: the shipped ``<algo>-<scenario>`` of the part's
scenario (a team-loss part's smaller team too), or for a transfer row ``brnn (SOURCE)``
the one of SOURCE; the ``+drag-ff`` row flies the BRNN's. Scripted pursuers record none.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import re
import sys
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
RESULTS = ROOT / "docs" / "results"
CHECKPOINTS = ROOT / "policy" / "checkpoints"
LEARNED = ("brnn", "maddpg")
#: How to re-fly each kind of part (said when one is stale).
REFLY = {
    "tables": "scripts/make_results.py --scenario {part}",
    "robustness": "scripts/robustness.py --part {part} --policy {policy}",
    "team-loss": "scripts/team_loss_results.py --scenario {part}",
    "learned-evader": "scripts/learned_evader_results.py --scenario {part}",
}
Row = dict[str, Any]


@dataclass(frozen=True)
class Saved:
    """One saved row and where it came from."""

    kind: str  # a key of REFLY
    part: str  # the part's name: its scenario, or "transfer"
    path: Path
    source: str  # the scenario whose shipped checkpoints it must have flown
    row: Row


def sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _load(path: Path) -> dict[str, Any]:
    return json.loads(path.read_text(encoding="utf-8"))


def saved_rows(results: Path = RESULTS) -> Iterator[Saved]:
    """Every saved row under ``results``, with the scenario whose checkpoints it flew."""
    for path in sorted(results.glob("*.json")):
        d = _load(path)
        for r in d["rows"]:
            yield Saved("tables", path.stem, path, d["scenario"], r)
    for path in sorted((results / "robustness").glob("*.json")):
        d = _load(path)
        for r in d["rows"]:
            m = re.fullmatch(r"\S+ \((.+)\)", str(r["policy"]))  # transfer: "brnn (5v2)"
            yield Saved("robustness", d["part"], path, m.group(1) if m else d["part"], r)
    for path in sorted((results / "team-loss").glob("*.json")):
        d = _load(path)
        for rows in d["columns"].values():
            for r in rows:
                yield Saved("team-loss", d["scenario"], path, d["scenario"], r)
    for path in sorted((results / "learned-evader").glob("*.json")):
        d = _load(path)
        for by_evader in d["rows"].values():
            for r in by_evader.values():
                yield Saved("learned-evader", d["scenario"], path, d["scenario"], r)


def algo_of(row: Row) -> str | None:
    """The learned algorithm a row flies (``brnn (5v2)``, ``brnn+drag-ff``: brnn), or None."""
    base = re.split(r"[ +]", str(row["policy"]), maxsplit=1)[0]
    return base if base in LEARNED else None


def problems(saved: Saved, checkpoints: Path = CHECKPOINTS) -> list[str]:
    """What is stale in one row (nothing: it is the shipped checkpoints')."""
    out = []
    algo = algo_of(saved.row)
    if algo is not None:
        ckpt = checkpoints / f"{algo}-{saved.source}.safetensors"
        got = saved.row.get("checkpoint_sha256")
        if not ckpt.is_file():
            out.append(f"flown with a {algo} checkpoint for {saved.source}, none is shipped")
        elif got is None:
            out.append("records no checkpoint (flown before results recorded them)")
        elif got != sha256(ckpt):
            out.append(f"flown with checkpoint {got[:12]}, the shipped {ckpt.name} is another")
    if saved.row.get("evader") == "learned":
        ev = checkpoints / f"evader-{saved.source}.safetensors"
        got = saved.row.get("evader_sha256")
        if got is None:
            out.append("records no learned-evader checkpoint")
        elif not ev.is_file() or got != sha256(ev):
            out.append(f"flown against evader {got[:12]}, not the shipped {ev.name}")
    return out


def check(results: Path = RESULTS, checkpoints: Path = CHECKPOINTS) -> list[str]:
    """One line per stale (part, policy): what is wrong and the command that re-flies it."""
    stale: dict[tuple[str, str, str], tuple[int, str]] = {}
    for s in saved_rows(results):
        for p in problems(s, checkpoints):
            key = (s.kind, s.part, str(s.row["policy"]).split(" ", 1)[0])
            n, first = stale.get(key, (0, p))
            stale[key] = (n + 1, first)
    lines = []
    for (kind, part, policy), (n, first) in sorted(stale.items()):
        cmd = REFLY[kind].format(part=part, policy=policy)
        lines.append(f"{kind} {part}, {policy}: {n} row(s) stale ({first}): re-fly `{cmd}`")
    return lines


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--results", type=Path, default=RESULTS, help="the saved parts' folder")
    args = ap.parse_args(argv)
    rows = list(saved_rows(args.results))
    if not rows:
        print(f"no saved results under {args.results}", file=sys.stderr)
        return 1
    lines = check(args.results)
    learned = sum(algo_of(s.row) is not None for s in rows)
    for line in lines:
        print(line)
    verdict = "stale" if lines else "every learned row flew the shipped checkpoints"
    print(f"{len(rows)} saved rows, {learned} of learned policies: {verdict}")
    return 1 if lines else 0


if __name__ == "__main__":
    sys.exit(main())
