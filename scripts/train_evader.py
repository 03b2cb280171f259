"""Train the learned evader by co-evolution (alternating best responses, issue 12).

Round 1 is the evader's best response to the pool of shipped pursuers (the rule-based
pursuer and the scenario's BRNN checkpoint). With ``--rounds N`` the sides alternate:
round 2 fine-tunes the BRNN against the pool of evaders (the threat evader and the
learned ones so far), round 3 trains the evader again against the grown pursuer pool
(starting from its last round), and so on; neither side forgets, as each meets the
other's whole history. Each round gets ``--round-minutes`` (or ``--generations``).

    nice -n 10 .venv/bin/python scripts/train_evader.py --scenario 3v1-fan \\
        --out runs/evader-3v1-fan --round-minutes 55

Every round writes its directory under ``--out`` (``round1-evader/best.safetensors``,
``latest.safetensors``, ``metrics.csv``; ``round2-pursuer/final.safetensors``), so a
cut-off run keeps what it had. Ship an evader by copying its best checkpoint to
``policy/checkpoints/evader-<scenario>.safetensors``, with its figures from
``scripts/learned_evader_results.py``.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from policy.evader_es import ESSettings, Progress, train_evader, train_pursuer  # noqa: E402
from policy.evader_net import LearnedEvader, load_evader  # noqa: E402
from policy.learned import LearnedPolicy, load_policy  # noqa: E402
from policy.registry import resolve_policy  # noqa: E402
from swarmcore import load_scenario  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--scenario", default="3v1-fan")
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--rounds", type=int, default=1, help="1: the evader's best response only")
    ap.add_argument("--round-minutes", type=float, default=None)
    ap.add_argument("--generations", type=int, default=None, help="per round")
    ap.add_argument("--population", type=int, default=24)
    ap.add_argument("--episodes", type=int, default=24, help="per candidate and pool member")
    ap.add_argument("--sigma", type=float, default=0.05)
    ap.add_argument("--lr", type=float, default=0.02)
    ap.add_argument("--pursuer-sigma", type=float, default=0.01)
    ap.add_argument("--pursuer-lr", type=float, default=0.002)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--probe-every", type=int, default=5)
    ap.add_argument("--probe-episodes", type=int, default=128)
    ap.add_argument("--hidden", type=int, default=32)
    ap.add_argument("--init-evader", type=Path, default=None)
    ap.add_argument("--pool", default="heuristic,brnn", help="the pursuers of round 1")
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args(argv)
    if args.rounds < 1:
        ap.error(f"--rounds must be at least 1, got {args.rounds}")
    if args.round_minutes is None and args.generations is None:
        ap.error("give a budget per round: --round-minutes or --generations")
    if args.out.exists() and any(args.out.iterdir()):
        ap.error(f"--out {args.out} is not empty: choose another")
    torch.set_num_threads(args.threads)
    sc = load_scenario(args.scenario)
    pursuers = [resolve_policy(p.strip(), sc) for p in args.pool.split(",") if p.strip()]
    evader: LearnedEvader | None = None
    if args.init_evader is not None:
        evader = load_evader(args.init_evader)
    evaders: list[LearnedEvader | None] = [None]  # the scenario's scripted (threat) evader
    t_start = time.monotonic()

    def show(p: Progress) -> None:
        probe = " ".join(f"{k} {v:.3f}" for k, v in p.probe.items())
        print(
            f"[{p.side} g{p.generation} {p.wall_s:6.0f} s] fitness {p.fitness:.4f} {probe}",
            flush=True,
        )

    for r in range(1, args.rounds + 1):
        t0 = time.monotonic()
        if r % 2:  # an evader round
            cfg = ESSettings(
                population=args.population,
                episodes=args.episodes,
                sigma=args.sigma,
                lr=args.lr,
                generations=args.generations,
                budget_minutes=args.round_minutes,
                seed=args.seed + r,
                probe_every=args.probe_every,
                probe_episodes=args.probe_episodes,
            )
            names = [p.name for p in pursuers]
            print(f"round {r}: the evader against {', '.join(names)}", flush=True)
            best = train_evader(
                sc,
                pursuers,
                cfg,
                args.out / f"round{r}-evader",
                init=evader,
                hidden=args.hidden,
                on_progress=show,
                meta_extra={"round": r},
            )
            evader = load_evader(best, name=f"learned-r{r}")
            evaders.append(evader)
        else:  # a pursuer round: the newest BRNN against every evader so far
            base = [p for p in pursuers if isinstance(p, LearnedPolicy)]
            if not base:
                ap.error("a pursuer round needs a BRNN in the pool (--pool ...,brnn)")
            cfg = ESSettings(
                population=args.population,
                episodes=args.episodes,
                sigma=args.pursuer_sigma,
                lr=args.pursuer_lr,
                generations=args.generations,
                budget_minutes=args.round_minutes,
                seed=args.seed + r,
            )
            print(f"round {r}: {base[-1].name} against {len(evaders)} evaders", flush=True)
            path = train_pursuer(
                sc, base[-1], evaders, cfg, args.out / f"round{r}-pursuer", on_progress=show
            )
            pursuers.append(load_policy(path, sc, name=f"brnn-r{r}"))
        print(f"round {r} took {time.monotonic() - t0:.0f} s", flush=True)
    print(f"done: {args.rounds} rounds in {time.monotonic() - t_start:.0f} s", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
