"""Print the run directory (of those given) whose best probe succeeded most often.

    .venv/bin/python scripts/pick_run.py RUN_DIR [RUN_DIR ...]

The training pipeline's choice between seeds (``scripts/train_policies.mk``): each run's
``best.safetensors`` records its probe's success in its metadata. Ties go to the first.
"""

from __future__ import annotations

import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from policy.checkpoint import read_checkpoint  # noqa: E402


def main(argv: list[str]) -> int:
    if not argv:
        print("usage: pick_run.py RUN_DIR [RUN_DIR ...]", file=sys.stderr)
        return 2
    score = [
        read_checkpoint(f"{r}/best.safetensors").meta["evaluation"]["probe_success"] for r in argv
    ]
    print(argv[max(range(len(argv)), key=score.__getitem__)])
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
