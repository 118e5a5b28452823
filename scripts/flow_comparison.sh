#!/usr/bin/env bash
# The flow-policy comparison of issue 3: BC, QAM, TRQAM (and its `external` λ variant) and FQL on
# the nominal gyroscope, `fl-noisy` data → BC pretraining → offline → online, same budget and
# seeds for every algorithm; then one table beside the report's TD3 and FL columns, the learning
# curves and the KL-tracking plot.
#
# Usage: scripts/flow_comparison.sh [OUT_DIR]            (default runs/flow-comparison)
# Budgets (environment variables): SEEDS="0 1 2" PRETRAIN=2000 OFFLINE=3000 ONLINE=25000
#   (batched environment steps, one update each) HIDDEN=64x2 ENVS=4 EPISODES=1000
#   ALGOS="trqam trqam-external qam fql bc" JOBS=2 (runs at once, one thread each)
#   OBSERVATION=errors (the agents' features; raw: the simulator's observation)
#   BIN=path/to/gyro-server (skips the build; default: build and use target/release)
# A run directory with a report.json is kept (rerunning resumes the comparison); wall time is
# printed at the end.
set -euo pipefail
cd "$(dirname "$0")/.."
out=${1:-runs/flow-comparison}
SEEDS=${SEEDS:-"0 1 2"}
PRETRAIN=${PRETRAIN:-2000}
OFFLINE=${OFFLINE:-3000}
ONLINE=${ONLINE:-25000}
HIDDEN=${HIDDEN:-64x2}
ENVS=${ENVS:-4}
EPISODES=${EPISODES:-1000}
ALGOS=${ALGOS:-"trqam trqam-external qam fql bc"}
JOBS=${JOBS:-2}
OBSERVATION=${OBSERVATION:-errors}
export RAYON_NUM_THREADS=1
start=$(date +%s)
if [ -n "${BIN:-}" ]; then
  bin=$BIN
else
  cargo build --release -q -p gyro-server
  bin=target/release/gyro-server
fi
mkdir -p "$out"
# shellcheck source=scripts/lib/queue.sh
source scripts/lib/queue.sh

data="$out/fl-noisy.safetensors"
[ -f "$data" ] || "$bin" dataset --preset fl-noisy --episodes "$EPISODES" --seed 1000 -o "$data"
common=(--dataset "$data" --pretrain-steps "$PRETRAIN" --offline-steps "$OFFLINE" --online-steps "$ONLINE"
        --set observation="$OBSERVATION" hidden="$HIDDEN" num_envs="$ENVS" eval_every=5000
        eval_trials=50 final_eval_trials=200 checkpoint_every=0 log_every=100)
runs=()
for seed in $SEEDS; do
  for name in $ALGOS; do
    dir="$out/$name-s$seed"; runs+=("$dir")
    case $name in
      bc) enqueue "$dir" --algo bc --seed "$seed" "${common[@]}" ;;
      trqam-external) enqueue "$dir" --algo trqam --seed "$seed" "${common[@]}" \
                        critic_hidden="$HIDDEN" lambda_mode=external ;;
      *) enqueue "$dir" --algo "$name" --seed "$seed" "${common[@]}" critic_hidden="$HIDDEN" ;;
    esac
  done
done
echo "${#queue[@]} runs: $PRETRAIN pretraining + $OFFLINE offline + $ONLINE online updates each"
drain
"$bin" compare --out "$out" "${runs[@]}"
echo "wall time: $(( $(date +%s) - start )) s"
