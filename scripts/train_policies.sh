#!/usr/bin/env bash
# Trains the shipped checkpoints: BRNN and MADDPG on every built-in scenario, the same
# episode budget and recipe for both algorithms, two runs at a time (this machine has 2
# cores), then copies each algorithm's best probed actor to
# policy/checkpoints/<algo>-<scenario>.safetensors and its metrics to docs/training/.
# Then: .venv/bin/python scripts/make_results.py
#
# Per scenario (the same for both algorithms):
# - 3v1-fan, two stages. Stage 1: demonstrator pure pursuit (heuristic), 1100 episodes,
#   seeds 0 and 1; the run whose best greedy probe is higher goes on (probe seeds are
#   disjoint from the evaluation seeds). Stage 2: that actor is the demonstrator (cloned,
#   3000 cloning updates), then FAN_STAGE2_EPISODES episodes of DDPG for a faster capture:
#   10-step returns, gamma 0.99 (a 10 s horizon instead of 2 s), a time cost of 0.1 per
#   second per pursuer, dense terms a tenth of stage 1's, 2000 critic warm-up updates,
#   noise 0.1 -> 0.03, a probe every 40 s; the shipped actor is the fastest probe with at
#   least 97 % success (the most successful one where none reaches it);
# - 3v1-triangle: demonstrator lead pursuit (intercept), 1400 episodes, seed 0, with a
#   longer cloning phase (1200 demonstration steps, 5000 cloning updates);
# - 5v2: demonstrator intercept, seed 0, two recipes: 700 episodes, and 450 episodes with
#   the longer cloning phase; the run with the higher best probe is shipped.
# The demonstrator is the better of the two scripted references in
# docs/calibration-table.md. About an hour and a half on this machine.
#
# Usage: scripts/train_policies.sh [RUNS_DIR]   (default runs/)
set -euo pipefail
cd "$(dirname "$0")/.."
RUNS=${1:-runs}
SWARMCTL=${SWARMCTL:-.venv/bin/swarmctl}
PY=${PY:-.venv/bin/python}
mkdir -p "$RUNS" docs/training
printf 'bc_env_steps = 1200\nbc_updates = 5000\n' > "$RUNS/strong_bc.toml"
cat > "$RUNS/fan_stage2.toml" <<'EOF'
bc_updates = 3000
n_step = 10
probe_min_success = 0.97
critic_warmup_updates = 2000
noise_start = 0.1
probe_every_s = 40.0
[reward]
track_weight = 0.005
r_far = 0.001
r_mid = 0.003
r_near = 0.01
time_cost_per_s = 0.1
EOF
FAN_STAGE2_EPISODES=1000

run() {  # scenario algo demo episodes seed out [extra...]
  local sc=$1 algo=$2 demo=$3 eps=$4 seed=$5 out=$6
  shift 6
  "$SWARMCTL" train --scenario "$sc" --algo "$algo" --demo "$demo" --episodes "$eps" \
    --seed "$seed" --out "$out" --quiet "$@" > "$out.log" 2>&1
}

pick() {  # run_dir...: the run with the highest best probe
  "$PY" - "$@" <<'EOF'
import sys
from policy.checkpoint import read_checkpoint
runs = sys.argv[1:]
score = [read_checkpoint(f"{r}/best.safetensors").meta["evaluation"]["probe_success"] for r in runs]
print(runs[max(range(len(runs)), key=score.__getitem__)])
EOF
}

ship() {  # scenario algo run_dir...: ship the run with the highest best probe
  local sc=$1 algo=$2
  shift 2
  local best
  best=$(pick "$@")
  cp "$best/best.safetensors" "policy/checkpoints/$algo-$sc.safetensors"
  cp "$best/metrics.csv" "docs/training/$algo-$sc.csv"
  echo "$algo-$sc: shipped $best"
}

for algo in brnn maddpg; do
  run 3v1-fan $algo heuristic 1100 0 "$RUNS/$algo-3v1-fan" &
  run 3v1-fan $algo heuristic 1100 1 "$RUNS/$algo-3v1-fan-s1" &
  wait
done
for algo in brnn maddpg; do
  stage1=$(pick "$RUNS/$algo-3v1-fan" "$RUNS/$algo-3v1-fan-s1")
  run 3v1-fan $algo "$stage1/best.safetensors" "$FAN_STAGE2_EPISODES" 0 \
    "$RUNS/$algo-3v1-fan-stage2" --gamma 0.99 --config "$RUNS/fan_stage2.toml" &
done
wait
for algo in brnn maddpg; do ship 3v1-fan $algo "$RUNS/$algo-3v1-fan-stage2"; done
for algo in brnn maddpg; do
  run 3v1-triangle $algo intercept 1400 0 "$RUNS/$algo-3v1-triangle" \
    --config "$RUNS/strong_bc.toml" &
done
wait
for algo in brnn maddpg; do ship 3v1-triangle $algo "$RUNS/$algo-3v1-triangle"; done
for algo in brnn maddpg; do run 5v2 $algo intercept 700 0 "$RUNS/$algo-5v2" & done
wait
for algo in brnn maddpg; do
  run 5v2 $algo intercept 450 0 "$RUNS/$algo-5v2-bc5k" --config "$RUNS/strong_bc.toml" &
done
wait
for algo in brnn maddpg; do ship 5v2 $algo "$RUNS/$algo-5v2" "$RUNS/$algo-5v2-bc5k"; done
