#!/usr/bin/env bash
# Trains the shipped checkpoints: BRNN and MADDPG on every built-in scenario, the same
# episode budget for both algorithms, two runs at a time (this machine has 2 cores), then
# copies each run's best probed actor to policy/checkpoints/<algo>-<scenario>.safetensors
# and its metrics to docs/training/. Then: .venv/bin/python scripts/make_results.py
#
# Demonstrator per scenario (cloned before DDPG, the same for both algorithms): the better
# of the two scripted references in docs/calibration-table.md: pure pursuit (heuristic)
# on 3v1-fan, lead pursuit (intercept) on 3v1-triangle and 5v2.
#
# Usage: scripts/train_policies.sh [RUNS_DIR]   (default runs/)
set -euo pipefail
cd "$(dirname "$0")/.."
RUNS=${1:-runs}
SWARMCTL=${SWARMCTL:-.venv/bin/swarmctl}
mkdir -p "$RUNS" docs/training

run() {  # scenario algo demo episodes
  "$SWARMCTL" train --scenario "$1" --algo "$2" --demo "$3" --episodes "$4" --seed 0 \
    --out "$RUNS/$2-$1" --quiet > "$RUNS/$2-$1.log" 2>&1
  cp "$RUNS/$2-$1/best.safetensors" "policy/checkpoints/$2-$1.safetensors"
  cp "$RUNS/$2-$1/metrics.csv" "docs/training/$2-$1.csv"  # the curves of RESULTS.md
}

for spec in "3v1-fan heuristic 1100" "3v1-triangle intercept 1400" "5v2 intercept 700"; do
  set -- $spec
  run "$1" brnn "$2" "$3" &
  run "$1" maddpg "$2" "$3" &
  wait
done
