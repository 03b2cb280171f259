"""The BRNN's batch-1 numpy path against another revision of it, call by call.

``policy/batch1.py`` (observation, actor, action head in numpy at batch 1: the bridge's
tick) is loaded twice: from this tree and from git revision ``--against`` (``git show
REV:policy/batch1.py``, imported as a module of its own). Both fly the shipped BRNN's
weights on the same random team states, alternating which goes first, so a loaded host's
drift falls on both; printed: the thread CPU p50 of each and their ratio, per stage, and
the largest difference between their actions (they must agree to float32 rounding).

Usage: ``.venv/bin/python bench/bench_batch1.py [--against HEAD~1] [--states 400]
[--reps 10] [--scenarios 5v2,3v1-fan]``
"""

from __future__ import annotations

import argparse
import importlib.util
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np
import torch

import policy.batch1 as this
from policy.registry import resolve_policy
from swarmcore.scenario import load_scenario

ROOT = Path(__file__).resolve().parent.parent


def _module_at(rev: str, tmp: Path) -> ModuleType:
    src = subprocess.run(
        ["git", "-C", str(ROOT), "show", f"{rev}:policy/batch1.py"],
        check=True,
        capture_output=True,
        text=True,
    ).stdout
    path = tmp / "batch1_at_rev.py"
    path.write_text(src, encoding="utf-8")
    spec = importlib.util.spec_from_file_location("batch1_at_rev", path)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _states(rng: np.random.Generator, n_p: int, n_e: int, k: int) -> list[tuple[Any, ...]]:
    """A plausible spread of teams (bench_tick's), some pursuers out, some evaders caught."""
    return [
        (
            rng.uniform((-600, -600, 60), (600, 600, 240), (n_p, 3)),
            rng.uniform(-15, 15, (n_p, 3)),
            rng.uniform(-0.5, 0.5, (n_p, 3)),
            rng.random(n_p) > 0.1,
            rng.uniform((-300, -300, 80), (300, 300, 200), (n_e, 3)),
            rng.uniform(-10, 10, (n_e, 3)),
            rng.random(n_e) > 0.2,
        )
        for _ in range(k)
    ]


def _bench(name: str, other: ModuleType, states: int, reps: int) -> None:
    sc = load_scenario(name)
    pol: Any = resolve_policy("brnn", sc)
    mods = {"this": this, "rev": other}
    actors = {k: m.Batch1Actor(pol.actor) for k, m in mods.items()}
    spec, lim, head = pol.spec, pol.limits, pol.head
    team = _states(np.random.default_rng(0), sc.n_pursuers, sc.n_evaders, states)
    stages = ("observation", "actor", "head", "all")
    ms: dict[str, dict[str, list[float]]] = {k: {s: [] for s in stages} for k in mods}
    worst = 0.0
    for rep in range(reps):
        for i, s in enumerate(team):
            out: dict[str, np.ndarray] = {}
            for k in ("this", "rev") if (i + rep) % 2 else ("rev", "this"):
                m, a, t = mods[k], actors[k], ms[k]
                c0 = time.thread_time()
                obs = m.observations_np(*s, spec)
                c1 = time.thread_time()
                unit = a(obs)
                c2 = time.thread_time()
                out[k] = m.unit_to_action_np(unit, lim, head)
                c3 = time.thread_time()
                for label, dt in zip(stages, (c1 - c0, c2 - c1, c3 - c2, c3 - c0), strict=True):
                    t[label].append(dt * 1e3)
            d = np.abs(out["this"] - out["rev"])
            d[:, 1] = np.abs(np.angle(np.exp(1j * (out["this"][:, 1] - out["rev"][:, 1]))))
            worst = max(worst, float(d.max()))
    print(f"{name} ({sc.n_pursuers} pursuers), {states} states x {reps}: thread CPU p50, ms")
    for label in stages:
        a, b = (float(np.median(ms[k][label])) for k in ("rev", "this"))
        print(f"  {label:<12} rev {a:7.3f}  this {b:7.3f}  rev/this {a / b:5.2f}x")
    print(f"  largest |action difference| {worst:.1e}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--against", default="HEAD~1", help="git revision to compare with")
    ap.add_argument("--states", type=int, default=400)
    ap.add_argument("--reps", type=int, default=10)
    ap.add_argument("--scenarios", default="5v2,3v1-fan")
    args = ap.parse_args()
    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory() as tmp:
        try:
            other = _module_at(args.against, Path(tmp))
        except subprocess.CalledProcessError as exc:
            sys.exit(f"bench_batch1: cannot read policy/batch1.py at {args.against}: {exc.stderr}")
        print(f"this tree against {args.against}")
        for name in args.scenarios.split(","):
            _bench(name, other, args.states, args.reps)


if __name__ == "__main__":
    main()
