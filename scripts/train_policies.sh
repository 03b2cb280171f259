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
# - 3v1-fan, stage 3: evolution strategies (`swarmctl finetune`) from stage 2's actor,
#   FAN_ES_GENERATIONS generations of 32 candidates x 64 episodes (sigma 0.01, Adam 0.002);
#   the shipped actor is the fastest probe with at least 97 % success;
# - 3v1-fan, stage 4 (BRNN only): evolution strategies against scripted evaders (below);
# - 3v1-triangle: demonstrator lead pursuit (intercept), 1400 episodes, seed 0, with a
#   longer cloning phase (1200 demonstration steps, 5000 cloning updates); then
#   evolution strategies as on 3v1-fan, TRI_ES_GENERATIONS generations;
# - 5v2: demonstrator intercept, seed 0: cloning on 1800 demonstration steps (5000
#   updates), then 4 DAgger rounds (the clone flies 900 steps, intercept labels them,
#   3000 updates), no DDPG; then evolution strategies, V52_ES_GENERATIONS generations of
#   32 candidates x 32 episodes (sigma 0.02, Adam 0.005).
# The demonstrator is the better of the two scripted references in
# docs/calibration-table.md. About three hours on this machine.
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
cat > "$RUNS/dagger.toml" <<'EOF'
bc_env_steps = 1800
bc_updates = 5000
dagger_rounds = 4
dagger_env_steps = 900
dagger_updates = 3000
EOF
FAN_ES_GENERATIONS=108
V52_ES_GENERATIONS=60
TRI_ES_GENERATIONS=60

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
for algo in brnn maddpg; do
  "$SWARMCTL" finetune --scenario 3v1-fan --init "$RUNS/$algo-3v1-fan-stage2/best.safetensors" \
    --out "$RUNS/$algo-3v1-fan-es" --generations "$FAN_ES_GENERATIONS" --population 32 \
    --episodes 64 --sigma 0.01 --lr 0.002 --quiet > "$RUNS/$algo-3v1-fan-es.log" 2>&1 &
done
wait
for algo in brnn maddpg; do
  ship 3v1-fan $algo "$RUNS/$algo-3v1-fan-stage2"
  cp "$RUNS/$algo-3v1-fan-es/best.safetensors" "policy/checkpoints/$algo-3v1-fan.safetensors"
  cp "$RUNS/$algo-3v1-fan-es/metrics.csv" "docs/training/$algo-3v1-fan-es.csv"
done
# 3v1-fan, stage 4 (issue 12; BRNN only so far: MADDPG has not been given this stage):
# evolution strategies against a mixture of scripted evaders (threat, straight, zigzag),
# two runs as the shipped actor was made: seed 21 for 4 generations, then seed 22 for 20
# from the first run's best probe; the shipped actor is the second run's best probe
# (generation 20). Not re-run end to end: the shipped one came from a --budget run
# (RESULTS.md, training section).
"$SWARMCTL" finetune --scenario 3v1-fan --init policy/checkpoints/brnn-3v1-fan.safetensors \
  --out "$RUNS/brnn-3v1-fan-evaders" --config docs/training/brnn-3v1-fan-evaders-es.toml \
  --generations 4 --seed 21 --quiet > "$RUNS/brnn-3v1-fan-evaders.log" 2>&1
"$SWARMCTL" finetune --scenario 3v1-fan --init "$RUNS/brnn-3v1-fan-evaders/best.safetensors" \
  --out "$RUNS/brnn-3v1-fan-evaders2" --config docs/training/brnn-3v1-fan-evaders2-es.toml \
  --generations 20 --seed 22 --quiet > "$RUNS/brnn-3v1-fan-evaders2.log" 2>&1
cp "$RUNS/brnn-3v1-fan-evaders2/best.safetensors" policy/checkpoints/brnn-3v1-fan.safetensors
for algo in brnn maddpg; do
  run 3v1-triangle $algo intercept 1400 0 "$RUNS/$algo-3v1-triangle" \
    --config "$RUNS/strong_bc.toml" &
done
wait
for algo in brnn maddpg; do
  "$SWARMCTL" finetune --scenario 3v1-triangle \
    --init "$RUNS/$algo-3v1-triangle/best.safetensors" --out "$RUNS/$algo-3v1-triangle-es" \
    --generations "$TRI_ES_GENERATIONS" --population 32 --episodes 64 --sigma 0.01 \
    --lr 0.002 --quiet > "$RUNS/$algo-3v1-triangle-es.log" 2>&1 &
done
wait
for algo in brnn maddpg; do
  ship 3v1-triangle $algo "$RUNS/$algo-3v1-triangle"
  cp "$RUNS/$algo-3v1-triangle-es/best.safetensors" \
    "policy/checkpoints/$algo-3v1-triangle.safetensors"
  cp "$RUNS/$algo-3v1-triangle-es/metrics.csv" "docs/training/$algo-3v1-triangle-es.csv"
done
for algo in brnn maddpg; do
  run 5v2 $algo intercept 1 0 "$RUNS/$algo-5v2-dagger" --config "$RUNS/dagger.toml" &
done
wait
for algo in brnn maddpg; do
  "$SWARMCTL" finetune --scenario 5v2 --init "$RUNS/$algo-5v2-dagger/best.safetensors" \
    --out "$RUNS/$algo-5v2-es" --generations "$V52_ES_GENERATIONS" --population 32 \
    --episodes 32 --sigma 0.02 --lr 0.005 --quiet > "$RUNS/$algo-5v2-es.log" 2>&1 &
done
wait
for algo in brnn maddpg; do
  ship 5v2 $algo "$RUNS/$algo-5v2-dagger"
  cp "$RUNS/$algo-5v2-es/best.safetensors" "policy/checkpoints/$algo-5v2.safetensors"
  cp "$RUNS/$algo-5v2-es/metrics.csv" "docs/training/$algo-5v2-es.csv"
done
