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
#   evolution strategies as on 3v1-fan, TRI_ES_GENERATIONS generations; then a
#   velocity-memory stage and a distillation stage as on 5v2 (below);
# - 5v2: demonstrator intercept, seed 0: cloning on 1800 demonstration steps (5000
#   updates), then 4 DAgger rounds (the clone flies 900 steps, intercept labels them,
#   3000 updates), no DDPG; then evolution strategies, V52_ES_GENERATIONS generations of
#   32 candidates x 32 episodes (sigma 0.02, Adam 0.005); then a stage with the evaders'
#   velocity memory against the threat and zigzag evaders, then DAgger from privileged
#   teachers (below), as on 3v1-triangle.
# The demonstrator is the better of the two scripted references in
# docs/calibration-table.md. The stages run as a dependency graph (train_policies.mk), in
# two lanes, one a core (JOBS=N: make -jN of the whole graph instead). Timed end to end at
# 644b1ec, every stage of both algorithms with the velocity-memory stages: 75.9 minutes on
# this 2-core machine (BENCHMARKS, "The training pipeline's wall time"), on a host that ran
# the same ES stages in about half session 24's walls (86.5 minutes then, without the
# memory stages): the host's speed, not the code, decides the 90-minute goal; the lanes
# were rebalanced after that run (see the .mk). The stage walls of docs/training/*.csv,
# recorded at the loads of the sessions that ran them, overstate it.
# The graph checked in minutes, every budget tiny (its checkpoints mean nothing):
#   make -f scripts/train_policies.mk -j2 RUNS=/tmp/smoke SMOKE=1
#
# Usage: scripts/train_policies.sh [RUNS_DIR]   (default runs/)
set -euo pipefail
cd "$(dirname "$0")/.."
RUNS=${1:-runs}
SWARMCTL=${SWARMCTL:-.venv/bin/swarmctl}
PY=${PY:-.venv/bin/python}
mkdir -p "$RUNS" docs/training
# Every stage of both algorithms, as a dependency graph (scripts/train_policies.mk), in two
# lanes of stages, one a core, the longest chain first in lane a.
MK=(make -f scripts/train_policies.mk RUNS="$RUNS" SWARMCTL="$SWARMCTL" PY="$PY")
"${MK[@]}" configs
if [[ -n "${JOBS:-}" ]]; then  # make's own order of the whole graph, JOBS stages at a time
  "${MK[@]}" -j"$JOBS" all
else  # two lanes, one a core, balanced by the walls measured end to end (see the .mk)
  "${MK[@]}" lane-a & lane_a=$!
  "${MK[@]}" lane-b & lane_b=$!
  rc=0
  wait "$lane_a" || rc=$?
  wait "$lane_b" || rc=$?
  ((rc == 0)) || { echo "a training lane failed (exit $rc): see $RUNS/*.log" >&2; exit "$rc"; }
fi

ship() {  # scenario algo run_dir...: the run with the highest best probe, and its metrics
  local sc=$1 algo=$2
  shift 2
  local best
  best=$("$PY" scripts/pick_run.py "$@")
  cp "$best/best.safetensors" "policy/checkpoints/$algo-$sc.safetensors"
  cp "$best/metrics.csv" "docs/training/$algo-$sc.csv"
  echo "$algo-$sc: shipped $best"
}

for algo in brnn maddpg; do
  ship 3v1-fan $algo "$RUNS/$algo-3v1-fan-stage2"
  cp "$RUNS/$algo-3v1-fan-es/best.safetensors" "policy/checkpoints/$algo-3v1-fan.safetensors"
  cp "$RUNS/$algo-3v1-fan-es/metrics.csv" "docs/training/$algo-3v1-fan-es.csv"
  ship 3v1-triangle $algo "$RUNS/$algo-3v1-triangle"
  cp "$RUNS/$algo-3v1-triangle-es/best.safetensors" \
    "policy/checkpoints/$algo-3v1-triangle.safetensors"
  cp "$RUNS/$algo-3v1-triangle-es/metrics.csv" "docs/training/$algo-3v1-triangle-es.csv"
  ship 5v2 $algo "$RUNS/$algo-5v2-dagger"
  cp "$RUNS/$algo-5v2-es/best.safetensors" "policy/checkpoints/$algo-5v2.safetensors"
  cp "$RUNS/$algo-5v2-es/metrics.csv" "docs/training/$algo-5v2-es.csv"
done
# 3v1-fan, stage 4 (issue 12; BRNN only so far: MADDPG has not been given this stage):
# evolution strategies against a mixture of scripted evaders (threat, straight, zigzag),
# two runs as the shipped actor was made: seed 21 for 4 generations, then seed 22 for 20
# from the first run's best probe; the shipped actor is the second run's best probe
# (generation 20). Not re-run end to end: the shipped one came from a --budget run
# (RESULTS.md, training section).
cp "$RUNS/brnn-3v1-fan-evaders2/best.safetensors" policy/checkpoints/brnn-3v1-fan.safetensors
# 5v2, a stage after ES (issue 12), both algorithms: the evaders' velocity memory
# (policy/memory.py) added to the observation at zero weight, then 72 generations of ES
# against the threat and zigzag evaders, threat weighted 4 (16 candidates x 16 episodes per
# evader, seed 42; docs/training/brnn-5v2-memory-es.toml). The shipped BRNN was that run's
# generation-72 probe (a --budget run stopped by hand at 141, from the BRNN shipped before
# it), the shipped MADDPG its best probe (generation 42) of a 72-generation run from the
# MADDPG shipped before it (RESULTS.md, training section). Not re-run end to end.
# 3v1-triangle, the same stage at this scenario's ES scale (sigma 0.01, Adam 0.002), 219
# generations, seed 44 (docs/training/brnn-3v1-triangle-memory-es.toml): the shipped BRNN
# was that run's generation-219 probe (a --budget run of 582 generations), the shipped
# MADDPG its best probe (generation 168). Not re-run end to end.
# Then, on both scenarios, the stage after the memory (issue 12), both algorithms: DAgger
# from privileged teachers (policy/distill.py, docs/training/brnn-<scenario>-distill.toml):
# the threat evader taught by the memory stage's actor itself, the zigzag evader by the
# course-reading scripted pursuer (policy/course.py), 32 rounds of 32 episodes per evader;
# its best probe within the shipping bar ships. The shipped ones were these runs from the
# shipped memory actors (RESULTS.md, training section).
for algo in brnn maddpg; do
  for sc in 5v2 3v1-triangle; do
    cp "$RUNS/$algo-$sc-memory/metrics.csv" "docs/training/$algo-$sc-memory-es.csv"
    cp "$RUNS/$algo-$sc-distill/metrics.csv" "docs/training/$algo-$sc-distill.csv"
    cp "$RUNS/$algo-$sc-distill/best.safetensors" "policy/checkpoints/$algo-$sc.safetensors"
  done
done
