#!/usr/bin/env bash
# The comparison of issue 4: TD3 with the report's preset, SAC and ParPI with every discrepancy,
# online from scratch on the gyroscope, ≥ 3 seeds and the same environment-step budget for every
# method; first on the nominal model, then under the report's domain randomization (TD3-report,
# SAC and one ParPI variant); then offline, ParPI-BRAC beside TRQAM on the same datasets.
# Each phase ends with `gyro-server compare`: a table beside the report's Table 17 / Table 19
# columns (control variation per sample, the report's convention, and per step), learning curves
# against updates and against environment steps.
#
# Usage: scripts/baseline_comparison.sh [OUT_DIR]          (default runs/baseline-comparison)
# Budgets (environment variables, defaults sized to about an hour on 2 cores):
#   SEEDS="0 1 2"  ENV_STEPS=60000 (per online run)  ENVS=4  UPDATES_PER_STEP=2
#   HIDDEN=64x2 (SAC and ParPI; TD3-report keeps its 700-70-10)  PARPI_HIDDEN=$HIDDEN (ParPI's
#     own width: BENCHMARKS.md's fifth study runs jsd at 128x2)
#   DISCREPANCIES="jsd rkl wd-sn wd-gp wd-gp0@0.01 hinge" (wd-gp[C][@W]: the gradient penalty
#     W·(‖∇f‖ − C)², default C = 1 and the spec's W = 10, which drives the policy to bang-bang
#     actions; wd-gp0@0.01 is the zero-centered penalty at the weight ParPI needs, see
#     ParpiConfig::gp_center)
#   PARPI_RANDOMIZED=wd-gp0@0.01 (the ParPI variant of phase 2)  BRAC_DISCREPANCY=wd-gp0@0.01
#     (ParPI-BRAC's in phase 3: with the spec's wd-sn it stays at 0 % within 3 000 updates)
#   OFFLINE_STEPS=3000  PRETRAIN=1000 (TRQAM)  OFFLINE_HIDDEN=128x2
#   DATASETS="fl-noisy mixed"  EPISODES=1000  JOBS=2 (runs at once, one thread each)
#   OBSERVATION=errors (what every agent's networks see: the tracking errors, the default; raw:
#     the simulator's observation, as the report's agents saw it — BENCHMARKS.md's earlier tables)
#   BIN=path/to/gyro-server (skips the build; default: build and use target/release)
#   PHASES="nominal randomized offline" (which phases to run; e.g. PHASES=randomized for the
#     Table 19 comparison alone)
# At the default 60 k environment steps the online methods are still learning (with the error
# features ParPI is at 8–40 % success at 50–75 k steps); BENCHMARKS.md's online tables use
# ENV_STEPS=200000, which takes ≈ 3 h here (ParPI 8–13 min, SAC 6–7 min per run, two at a time).
# A run directory with a report.json is kept (rerunning resumes the comparison); wall time is
# printed at the end.
set -euo pipefail
cd "$(dirname "$0")/.."
out=${1:-runs/baseline-comparison}
SEEDS=${SEEDS:-"0 1 2"}
ENV_STEPS=${ENV_STEPS:-60000}
ENVS=${ENVS:-4}
UPDATES_PER_STEP=${UPDATES_PER_STEP:-2}
HIDDEN=${HIDDEN:-64x2}
PARPI_HIDDEN=${PARPI_HIDDEN:-$HIDDEN}
DISCREPANCIES=${DISCREPANCIES:-"jsd rkl wd-sn wd-gp wd-gp0@0.01 hinge"}
PARPI_RANDOMIZED=${PARPI_RANDOMIZED:-wd-gp0@0.01}
BRAC_DISCREPANCY=${BRAC_DISCREPANCY:-wd-gp0@0.01}
OFFLINE_STEPS=${OFFLINE_STEPS:-3000}
PRETRAIN=${PRETRAIN:-1000}
OFFLINE_HIDDEN=${OFFLINE_HIDDEN:-128x2}
DATASETS=${DATASETS:-"fl-noisy mixed"}
EPISODES=${EPISODES:-1000}
JOBS=${JOBS:-2}
OBSERVATION=${OBSERVATION:-errors}
PHASES=${PHASES:-"nominal randomized offline"}
for phase in $PHASES; do
  case $phase in
    nominal|randomized|offline) ;;
    *) echo "unknown phase '$phase' in PHASES (nominal, randomized, offline)" >&2; exit 2 ;;
  esac
done
wants() { [[ " $PHASES " == *" $1 "* ]]; }
export RAYON_NUM_THREADS=1
start=$(date +%s)
if [ -n "${BIN:-}" ]; then
  bin=$BIN
else
  cargo build --release -q -p gyro-server
  bin=target/release/gyro-server
fi
mkdir -p "$out"

batched=$(( ENV_STEPS / ENVS ))
updates=$(( batched * UPDATES_PER_STEP ))
eval_every=$(( updates / 6 ))
online=(--offline-steps 0 --online-steps "$batched"
        --set observation="$OBSERVATION" num_envs="$ENVS" updates_per_step="$UPDATES_PER_STEP" warmup_steps=$(( 5000 / ENVS ))
        eval_every="$eval_every" eval_trials=50 final_eval_trials=200 checkpoint_every=0 log_every=500)

# The `--set` arguments of a DISCREPANCIES entry (wd-gp[C][@W] carries the penalty's C and W).
parpi_set() {
  case $1 in
    wd-gp*)
      local rest=${1#wd-gp} center weight
      center=${rest%%@*}
      [[ $rest == *@* ]] && weight=${rest#*@}
      echo "discrepancy=wd-gp${center:+ gp_center=$center}${weight:+ gp_weight=$weight}" ;;
    *) echo "discrepancy=$1" ;;
  esac
}

# shellcheck source=scripts/lib/queue.sh
source scripts/lib/queue.sh

# Phase 1: nominal model, online from scratch.
if wants nominal; then
  nominal=()
  for seed in $SEEDS; do
    d="$out/nominal/td3-report-s$seed"; nominal+=("$d")
    enqueue "$d" --algo td3 --seed "$seed" "${online[@]}" preset=report
    d="$out/nominal/sac-s$seed"; nominal+=("$d")
    enqueue "$d" --algo sac --seed "$seed" "${online[@]}" hidden="$HIDDEN"
    for disc in $DISCREPANCIES; do
      d="$out/nominal/parpi-$disc-s$seed"; nominal+=("$d")
      # shellcheck disable=SC2046 # parpi_set's words are separate settings
      enqueue "$d" --algo parpi --seed "$seed" "${online[@]}" hidden="$PARPI_HIDDEN" $(parpi_set "$disc")
    done
  done
  mkdir -p "$out/nominal"
  echo "phase 1: nominal model, ${#queue[@]} runs of $ENV_STEPS environment steps ($updates updates)"
  drain
  "$bin" compare --out "$out/nominal" "${nominal[@]}" > /dev/null
fi

# Phase 2: the report's domain randomization (inertias ±30 %, friction), evaluated under it.
if wants randomized; then
  randomized=()
  for seed in $SEEDS; do
    d="$out/randomized/td3-report-s$seed"; randomized+=("$d")
    enqueue "$d" --algo td3 --seed "$seed" --randomization report "${online[@]}" preset=report
    d="$out/randomized/sac-s$seed"; randomized+=("$d")
    enqueue "$d" --algo sac --seed "$seed" --randomization report "${online[@]}" hidden="$HIDDEN"
    d="$out/randomized/parpi-$PARPI_RANDOMIZED-s$seed"; randomized+=("$d")
    # shellcheck disable=SC2046
    enqueue "$d" --algo parpi --seed "$seed" --randomization report "${online[@]}" hidden="$PARPI_HIDDEN" \
      $(parpi_set "$PARPI_RANDOMIZED")
  done
  mkdir -p "$out/randomized"
  echo "phase 2: report randomization, ${#queue[@]} runs"
  drain
  "$bin" compare --out "$out/randomized" "${randomized[@]}" > /dev/null
fi

# Phase 3: offline, ParPI-BRAC beside TRQAM on the same datasets.
if wants offline; then
  mkdir -p "$out/offline"
  for name in $DATASETS; do
    data="$out/offline/$name.safetensors"
    [ -f "$data" ] || "$bin" dataset --preset "$name" --episodes "$EPISODES" --seed 1000 -o "$data" > /dev/null
  done
  offline_common=(--offline-steps "$OFFLINE_STEPS" --online-steps 0
                  --set observation="$OBSERVATION" eval_every=$(( OFFLINE_STEPS / 3 )) eval_trials=50 final_eval_trials=200
                  checkpoint_every=0 log_every=250)
  for name in $DATASETS; do
    runs=()
    for seed in $SEEDS; do
      d="$out/offline/$name/parpi-brac-s$seed"; runs+=("$d")
      # shellcheck disable=SC2046
      enqueue "$d" --algo parpi --seed "$seed" --dataset "$out/offline/$name.safetensors" \
        "${offline_common[@]}" hidden="$OFFLINE_HIDDEN" offline=true $(parpi_set "$BRAC_DISCREPANCY")
      d="$out/offline/$name/trqam-s$seed"; runs+=("$d")
      enqueue "$d" --algo trqam --seed "$seed" --dataset "$out/offline/$name.safetensors" \
        --pretrain-steps "$PRETRAIN" "${offline_common[@]}" hidden="$OFFLINE_HIDDEN" \
        critic_hidden="$OFFLINE_HIDDEN"
    done
    mkdir -p "$out/offline/$name"
    echo "phase 3: offline on $name, ${#queue[@]} runs of $OFFLINE_STEPS updates"
    drain
    "$bin" compare --out "$out/offline/$name" "${runs[@]}" > /dev/null
  done
fi

for table in "$out"/nominal/comparison.md "$out"/randomized/comparison.md "$out"/offline/*/comparison.md; do
  [ -f "$table" ] || continue
  echo; echo "## $table"; cat "$table"
done
echo "wall time: $(( $(date +%s) - start )) s"
