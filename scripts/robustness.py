"""The robustness matrix and the team-size transfer table of RESULTS.md.

``make robustness`` (``.venv/bin/python scripts/robustness.py``) flies them from the shipped
checkpoints and writes ``docs/results/robustness.md``, which ``scripts/make_results.py
--assemble`` puts into RESULTS.md (``make results`` flies every table). Each part's figures
are kept in ``docs/results/robustness/<part>.json``, so one part can be re-run alone
(``--part 5v2``), one policy's rows re-flown beside the saved others (``--policy brnn``,
after a new checkpoint ships; one kind of column alone, ``--column team-loss``, after a
change to what it flies: every policy flies its own episodes of the same seeds, so a row
does not depend on which others were flown with it) and the page re-rendered without
flying (``--assemble``).

- Matrix, per built-in scenario: every policy (rule-based, intercept, MADDPG, BRNN) x
  evader (threat, straight, hover, zigzag) x dynamics (point mass, randomized, multirotor) x team
  loss (whole team; one random pursuer out from 10 s, against the threat evader), every
  policy on the same seeded episodes (``policy.evaluate``); the multirotor columns have one
  row more, ``brnn+drag-ff`` (:data:`EXTRA_ROWS`: the BRNN as ``swarmctl engage`` flies it
  on an airframe with drag).
- Transfer: the 3v1-fan BRNN on a 4v1 variant, the 5v2 BRNN on 6v2 and 7v3 variants
  (``docs/results/scenarios/``), beside the scripted pursuers on the same episodes.
  MADDPG cannot fly them: one network per agent, for the team size it was trained on.
"""

from __future__ import annotations

import argparse
import json
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import torch

from policy.drag_comp import DRAG_FF_SUFFIX, DragCompensated
from policy.evaluate import evaluate
from policy.learned import load_policy, shipped_checkpoint
from policy.registry import PolicySpecError, resolve_policy
from swarmcore import builtin_scenarios, load_scenario
from swarmcore.evader import EVADER_STRATEGIES, with_evader
from swarmcore.randomization import RandomizationConfig
from swarmcore.team_loss import TeamLoss

ROOT = Path(__file__).resolve().parent.parent
OUT = ROOT / "docs" / "results" / "robustness.md"
PARTS = ROOT / "docs" / "results" / "robustness"
VARIANTS = ROOT / "docs" / "results" / "scenarios"
POLICIES = ("heuristic", "intercept", "maddpg", "brnn")
#: Rows only some dynamics' columns have: the BRNN with drag compensation
#: (:class:`~policy.drag_comp.DragCompensated`), as ``swarmctl engage`` flies it on an
#: airframe with drag by default; the point mass and the randomized dynamics have none.
EXTRA_ROWS = {"multirotor": ("brnn" + DRAG_FF_SUFFIX,)}
ALL_POLICIES = (*POLICIES, *dict.fromkeys(p for ps in EXTRA_ROWS.values() for p in ps))
LOSS = TeamLoss(count=1, at_s=10.0)
#: Issue 12's targets.
TARGET_SCRIPTED = 0.95
TARGET_LOSS_5V2 = 0.80
#: (variant file, the built-in whose BRNN flies it)
TRANSFER = (("4v1-fan", "3v1-fan"), ("6v2", "5v2"), ("7v3", "5v2"))
#: The matrix's columns: (label, evader, dynamics, team loss); new ones go at the end (the
#: saved figures name their column by index).
DYNAMICS = (
    ("pointmass", "point mass"),
    ("randomized", "randomized dynamics"),
    ("multirotor", "multirotor dynamics"),
)
CELLS: list[tuple[str, str, str, TeamLoss | None]] = [
    (lab, ev, dyn, loss)
    for dyn in ("pointmass", "randomized", "multirotor")
    for lab, ev, loss in [
        *[(e, e, None) for e in EVADER_STRATEGIES],
        ("threat, 1 lost at 10 s", "threat", LOSS),
    ]
]

#: ``--column`` of the team-loss columns (the others are named by their evader).
TEAM_LOSS_COLUMN = "team-loss"
#: The order the columns are flown in: the threat evader and team loss first.
ORDER = (0, 4, 5, 9, 10, 14, 1, 2, 3, 6, 7, 8, 11, 12, 13)
Row = dict[str, Any]


def _cell(args: tuple[str, int, int, int, tuple[str, ...]]) -> tuple[float, list[Row]]:
    """One scenario and column, every policy of ``policies`` on the same episodes (a
    worker's job)."""
    name, idx, episodes, seed, policies = args
    torch.set_num_threads(1)
    t0 = time.perf_counter()
    label, evader, dyn, loss = CELLS[idx]
    sc = with_evader(load_scenario(name), evader)
    pols: list[Any] = []
    for spec in policies:
        if spec not in POLICIES and spec not in EXTRA_ROWS.get(dyn, ()):
            continue  # a row this column does not have
        try:
            if spec.endswith(DRAG_FF_SUFFIX):
                inner = resolve_policy(spec.removesuffix(DRAG_FF_SUFFIX), sc)
                pols.append(DragCompensated(inner, sc))
            else:
                pols.append(resolve_policy(spec, sc))
        except PolicySpecError as exc:  # a checkpoint not shipped: the row stays empty
            print(f"{name}: skipping {spec}: {exc}", flush=True)
    if not pols:
        return time.perf_counter() - t0, []
    rz = RandomizationConfig() if dyn == "randomized" else None
    res = evaluate(
        sc,
        pols,
        episodes=episodes,
        seed=seed,
        randomization=rz,
        team_loss=loss,
        dynamics="multirotor" if dyn == "multirotor" else "pointmass",
    )
    rows = [{**r.to_json(), "cell": idx, "label": label} for r in res]
    return time.perf_counter() - t0, rows


def _transfer(args: tuple[str, str, int, int, tuple[str, ...]]) -> tuple[float, list[Row]]:
    variant, source, episodes, seed, policies = args
    torch.set_num_threads(1)
    t0 = time.perf_counter()
    sc = load_scenario(VARIANTS / f"{variant}.toml")
    pols = [resolve_policy(p, sc) for p in ("heuristic", "intercept") if p in policies]
    ckpt = shipped_checkpoint("brnn", source)
    if ckpt is not None and "brnn" in policies:
        pols.append(load_policy(ckpt, sc, name=f"brnn ({source})"))
    rows = [r.to_json() for r in evaluate(sc, pols, episodes=episodes, seed=seed)]
    return time.perf_counter() - t0, rows


def column_kind(idx: int) -> str:
    """A column's kind whatever its dynamics: its evader, or ``team-loss``."""
    _label, evader, _dyn, loss = CELLS[idx]
    return TEAM_LOSS_COLUMN if loss is not None else evader


def _policy_of(row: Row) -> str:
    """A row's policy as ``--policy`` names it (the transfer's ``brnn (3v1-fan)``: brnn)."""
    return str(row["policy"]).split(" ", 1)[0]


def fly(
    parts: list[str],
    episodes: int,
    seed: int,
    jobs: int,
    dynamics: str | None = None,
    policies: tuple[str, ...] = ALL_POLICIES,
    column: str | None = None,
) -> None:
    """Fly ``parts`` (scenario names and/or ``transfer``) and save each one's figures;
    ``dynamics``: only that dynamics' columns, ``column``: only that kind of column
    (:func:`column_kind`), ``policies``: only their rows, merged into a part's saved
    figures (which must be of the same episodes and seed)."""
    PARTS.mkdir(parents=True, exist_ok=True)
    jobs_of: dict[str, list[Any]] = {}
    partial = dynamics is not None or column is not None or set(policies) != set(ALL_POLICIES)
    for part in parts:
        if part == "transfer":
            jobs_of[part] = [("t", (v, s, episodes, seed, policies)) for v, s in TRANSFER]
        else:
            cols = [
                i
                for i in ORDER
                if (dynamics is None or CELLS[i][2] == dynamics)
                and (column is None or column_kind(i) == column)
            ]
            jobs_of[part] = [("m", (part, i, episodes, seed, policies)) for i in cols]
        old = _load(part) if partial else None
        matches = old is not None and (old["episodes"], old["seed"]) == (episodes, seed)
        if set(policies) != set(ALL_POLICIES) and not matches:
            raise SystemExit(
                f"--part {part}: the saved figures are not of {episodes} episodes and seed "
                f"{seed} (or none are saved): fly the whole part before re-flying some of it"
            )
    t0 = time.perf_counter()
    with ProcessPoolExecutor(max_workers=jobs) as pool:
        futs = {
            part: [pool.submit(_transfer if k == "t" else _cell, a) for k, a in js]
            for part, js in jobs_of.items()
        }
        for part, fs in futs.items():
            done: list[tuple[float, list[Row]]] = []
            old = _load(part) if partial else None
            if old is not None and old["episodes"] == episodes and old["seed"] == seed:
                if part == "transfer":
                    mine = {a[0] for _k, a in jobs_of[part]}
                    kept = [
                        r
                        for r in old["rows"]
                        if r["scenario"] not in mine or _policy_of(r) not in policies
                    ]
                else:
                    mine = {a[1] for _k, a in jobs_of[part]}
                    kept = [
                        r
                        for r in old["rows"]
                        if r["cell"] not in mine or _policy_of(r) not in policies
                    ]
                # The kept rows' share of the part's worker time is not known: a part
                # re-flown in part records none (it once added the whole old figure).
                done.append((0.0, kept))
                fs = [None, *fs]  # type: ignore[list-item]
            for f in fs:
                if f is None:
                    continue  # saved after every cell: an interrupted run keeps what it flew
                done.append(f.result())
                out = {
                    "part": part,
                    "episodes": episodes,
                    "seed": seed,
                    "jobs": jobs,
                    # Every policy in every cell (a re-flown policy's rows do not
                    # complete a cell another policy was never flown in).
                    "complete": {(r.get("cell"), _policy_of(r)) for _, rs in done for r in rs}
                    >= {(c, p) for c in range(len(CELLS)) for p in POLICIES}
                    if part != "transfer"
                    else len(done) == len(fs),
                    "cpu_s": None if partial else round(sum(w for w, _ in done), 1),
                    "rows": [r for _, rows in done for r in rows],
                }
                path = PARTS / f"{part}.json"
                path.write_text(json.dumps(out, indent=1) + "\n", encoding="utf-8")
            flown_s = sum(w for w, _ in done)
            print(f"{part}: {flown_s:.0f} s of worker time this run, wrote {path}", flush=True)
    print(f"flown in {time.perf_counter() - t0:.0f} s wall with {jobs} workers", flush=True)


def fmt_cell(r: Row) -> str:
    """A matrix cell: success (95 % interval), mean capture time."""
    lo, hi = r["success_ci95"]
    t = r["capture_time_s_mean"]
    ts = "—" if t is None else f"{t:.1f} s"
    return f"{100 * r['success_rate']:.1f} % ({100 * lo:.0f}–{100 * hi:.0f}), {ts}"


def _load(part: str) -> dict[str, Any] | None:
    path = PARTS / f"{part}.json"
    return json.loads(path.read_text(encoding="utf-8")) if path.exists() else None


def _missing() -> str:
    """What the matrix lacks, said from what the code base has."""
    out = []
    out.append(
        "Multirotor: `swarmcore/multirotor.py` (`eval --dynamics multirotor`: attitude "
        "and rate loops, yaw slew limit, motor lag, drag, gusts; its default airframe), "
        "flown with `--dynamics multirotor`; a table not flown yet says so. Its "
        "`brnn+drag-ff` row is the BRNN with drag compensation (`policy/drag_comp.py`), "
        "as `swarmctl engage` flies it on an airframe with drag unless told otherwise."
    )
    if "learned" not in EVADER_STRATEGIES:
        out.append(
            "The learned evader is not a column here: it has its own table, against the "
            "threat evader, in the section on it (`scripts/learned_evader_results.py`)."
        )
    return " ".join(out)


def render() -> str:
    names = builtin_scenarios()
    data = {n: _load(n) for n in [*names, "transfer"]}
    flown = [d for d in data.values() if d is not None]
    cpus = [d["cpu_s"] for d in flown]
    cpu = None if None in cpus else sum(cpus)
    eps = sorted({d["episodes"] for d in flown})
    lines = [
        "## Robustness: evaders, dynamics, team loss",
        "",
        f"{' / '.join(map(str, eps)) or 'No'} episodes per cell (each table says its own), "
        "evaluation seed 0, every policy on the same episodes (deployments, process noise, "
        "randomised dynamics and lost pursuers); each cell: success (95 % Wilson interval), "
        "mean capture time of the captured. Evaders (`swarmcore/evader.py`): `threat` is the "
        "calibrated default, `straight` cruises to its exit and hovers just inside it, "
        "`hover` holds its spawn point, `zigzag` flies full-speed legs 45° either side of "
        "its exit course. Randomized (`swarmcore/randomization.py`, its defaults): per "
        "episode the pursuers' top speed x 0.85-1.15, attitude lag x 0.5-2, thrust mapping "
        "x 0.8-1.2, control latency 0-0.2 s, observation noise up to 3 m / 0.5 m/s, stale "
        "telemetry up to 20 % of steps. Team loss: one random pursuer (the same for every "
        "policy) out of the team from 10 s: not observed, not moving, not counted.",
        "",
        _missing(),
        "",
        "Regenerate: `make robustness` (`.venv/bin/python scripts/robustness.py`; one part: "
        "`--part 5v2`), which puts this page into RESULTS.md; `make results` flies it with "
        "every other table. "
        + (
            "Some parts were last re-flown in part, so no worker time is recorded."
            if cpu is None
            else f"Flown in {cpu / 60:.0f} minutes of worker time in all on this 2-core machine."
        ),
        "",
    ]
    verdicts = []
    for name in names:
        d = data[name]
        if d is None:
            lines += [
                f"### {name}",
                "",
                f"Not flown yet: `scripts/robustness.py --part {name}`.",
                "",
            ]
            continue
        by = {(r["cell"], r["policy"]): r for r in d["rows"]}
        for dyn, title in DYNAMICS:
            idx = [i for i, c in enumerate(CELLS) if c[2] == dyn]
            if not any((i, p) in by for i in idx for p in POLICIES):
                lines += [f"### {name}, {title}", "", f"Not flown yet (`--dynamics {dyn}`).", ""]
                continue
            lines += [
                f"### {name}, {title}",
                "",
                f"{d['episodes']} episodes per cell, seed {d['seed']}"
                + ("." if d.get("complete", True) else "; **interrupted**: — is a cell not flown."),
                "",
                "| policy | " + " | ".join(CELLS[i][0] for i in idx) + " |",
                "|---|" + "---|" * len(idx),
            ]
            for pol in (*POLICIES, *EXTRA_ROWS.get(dyn, ())):
                row = [by.get((i, pol)) for i in idx]
                if all(r is None for r in row):
                    continue
                cells = ["—" if r is None else fmt_cell(r) for r in row]
                lines.append(f"| {pol} | " + " | ".join(cells) + " |")
            lines.append("")
            for i in idx:
                brnn = by.get((i, "brnn"))
                if brnn is None:
                    continue
                sr = brnn["success_rate"]
                if CELLS[i][3] is None:
                    verdicts.append(
                        f"- {name}, {title}, {CELLS[i][0]}: BRNN {100 * sr:.1f} % (target >= "
                        f"{100 * TARGET_SCRIPTED:.0f} %): "
                        f"{'met' if sr >= TARGET_SCRIPTED else '**not met**'}"
                    )
                elif name == "5v2":
                    verdicts.append(
                        f"- 5v2, {title}, one pursuer lost at 10 s: BRNN {100 * sr:.1f} % "
                        f"(target >= {100 * TARGET_LOSS_5V2:.0f} %): "
                        f"{'met' if sr >= TARGET_LOSS_5V2 else '**not met**'}"
                    )
    lines += ["### Targets of issue 12 (BRNN)", "", *verdicts, ""]
    t = data["transfer"]
    lines += [
        "### Team-size transfer",
        "",
        "A BRNN flies any team size (its recurrent layer runs over the pursuers it is "
        "given); the variants (`docs/results/scenarios/`) are the built-in scenario with "
        "other teams and nothing else changed. MADDPG cannot fly them by construction: one "
        "actor per agent, trained for one team size.",
        "",
    ]
    if t is None:
        lines += ["Not flown yet: `scripts/robustness.py --part transfer`.", ""]
    else:
        lines += [
            f"{t['episodes']} episodes per row, seed {t['seed']}"
            + ("." if t.get("complete", True) else "; **interrupted**: a variant is missing."),
            "",
            "| variant | policy | success (95 % CI) | capture time |",
            "|---|---|---|---|",
        ]
        for variant, _src in TRANSFER:
            for r in t["rows"]:
                if r["scenario"] == variant:
                    lines.append(
                        f"| {variant} | {r['policy']} | {fmt_cell(r).replace(', ', ' | ', 1)} |"
                    )
            lines.append(f"| {variant} | maddpg | cannot fly it (fixed team size) | — |")
        lines.append("")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--part", action="append", help="fly only this scenario or 'transfer'")
    ap.add_argument("--episodes", type=int, default=200)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--jobs", type=int, default=2, help="worker processes (one thread each)")
    ap.add_argument("--assemble", action="store_true", help="only render the saved figures")
    ap.add_argument(
        "--dynamics",
        choices=[d for d, _ in DYNAMICS],
        help="fly only this dynamics' columns, kept beside the saved others",
    )
    ap.add_argument(
        "--policy",
        action="append",
        choices=ALL_POLICIES,
        help="fly only this policy's rows (repeatable), kept beside the saved others "
        "(brnn+drag-ff: the multirotor columns only)",
    )
    ap.add_argument(
        "--column",
        choices=[*EVADER_STRATEGIES, TEAM_LOSS_COLUMN],
        help="fly only this kind of column (an evader's, or the team loss) in every "
        "dynamics (or --dynamics'), kept beside the saved others",
    )
    args = ap.parse_args()
    known = [*builtin_scenarios(), "transfer"]
    for part in args.part or []:
        if part not in known:
            ap.error(f"--part {part!r}: expected one of {', '.join(known)}")
    if not args.assemble:
        policies = tuple(p for p in ALL_POLICIES if p in (args.policy or ALL_POLICIES))
        fly(
            *(args.part or known, args.episodes, args.seed, args.jobs),
            *(args.dynamics, policies, args.column),
        )
    OUT.write_text(render(), encoding="utf-8")
    print(f"wrote {OUT}")


if __name__ == "__main__":
    main()
