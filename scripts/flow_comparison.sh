#!/usr/bin/env bash
# The flow-policy comparison of issue 3: BC, QAM, TRQAM (and its `external` λ variant) and FQL on
# the nominal gyroscope, `fl-noisy` data → BC pretraining → offline → online, same budget and
# seeds for every algorithm; then one table beside the report's TD3 and FL columns, the learning
# curves and the KL-tracking plot.
#
# Usage: scripts/flow_comparison.sh [OUT_DIR]            (default runs/flow-comparison)
# Budgets (environment variables): SEEDS="0 1 2" PRETRAIN=2000 OFFLINE=1500 ONLINE=1000
#   HIDDEN=128x2 ENVS=8 EPISODES=1000. Wall time is printed at the end.
set -euo pipefail
cd "$(dirname "$0")/.."
out=${1:-runs/flow-comparison}
SEEDS=${SEEDS:-"0 1 2"}
PRETRAIN=${PRETRAIN:-2000}
OFFLINE=${OFFLINE:-1500}
ONLINE=${ONLINE:-1000}
HIDDEN=${HIDDEN:-128x2}
ENVS=${ENVS:-8}
EPISODES=${EPISODES:-1000}
export RAYON_NUM_THREADS=${RAYON_NUM_THREADS:-1}
start=$(date +%s)
cargo build --release -q -p gyro-server
bin=target/release/gyro-server
mkdir -p "$out"
data="$out/fl-noisy.safetensors"
[ -f "$data" ] || "$bin" dataset --preset fl-noisy --episodes "$EPISODES" --seed 1000 -o "$data"
common=(--dataset "$data" --pretrain-steps "$PRETRAIN" --offline-steps "$OFFLINE" --online-steps "$ONLINE"
        --set hidden="$HIDDEN" num_envs="$ENVS" eval_every=500 eval_trials=50 final_eval_trials=200
        checkpoint_every=0 log_every=100)
runs=()
for seed in $SEEDS; do
  for algo in bc qam trqam fql; do
    dir="$out/$algo-s$seed"
    extra=()
    [ "$algo" = bc ] || extra=(critic_hidden="$HIDDEN")
    [ -f "$dir/report.json" ] || "$bin" train --algo "$algo" --seed "$seed" --out "$dir" "${common[@]}" "${extra[@]}" > "$dir.log" 2>&1 || { echo "run $dir failed, see $dir.log"; exit 1; }
    runs+=("$dir")
  done
  dir="$out/trqam-external-s$seed"
  [ -f "$dir/report.json" ] || "$bin" train --algo trqam --seed "$seed" --out "$dir" "${common[@]}" critic_hidden="$HIDDEN" lambda_mode=external > "$dir.log" 2>&1 || { echo "run $dir failed"; exit 1; }
  runs+=("$dir")
done
"$bin" compare --out "$out" "${runs[@]}"
echo "wall time: $(( $(date +%s) - start )) s"
