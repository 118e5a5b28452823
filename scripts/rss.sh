#!/usr/bin/env bash
# Resident memory of the servers (release build), reproducibly: idle `gyro-server sim`, idle
# `gyro-server learner`, and the learner with 4 concurrent runs. Everything listens on loopback
# ports chosen by the kernel and is stopped at the end.
#
# Usage: scripts/rss.sh
# Knobs (environment variables): ALGO=trqam HIDDEN=256x3 EPISODES=100 SECONDS_RUNNING=20 RUNS=4
#   IDLE_SECONDS=3. The runs are offline-only (10⁶ updates, stopped after SECONDS_RUNNING) on an
#   `fl-noisy` preset of EPISODES episodes. Prints a Markdown table of VmRSS (current) and VmHWM
#   (peak) in MiB, read from /proc/PID/status.
set -euo pipefail
cd "$(dirname "$0")/.."
ALGO=${ALGO:-trqam}
HIDDEN=${HIDDEN:-256x3}
EPISODES=${EPISODES:-100}
SECONDS_RUNNING=${SECONDS_RUNNING:-20}
RUNS=${RUNS:-4}
IDLE_SECONDS=${IDLE_SECONDS:-3}
cargo build --release -q -p gyro-server
bin=${CARGO_TARGET_DIR:-target}/release/gyro-server
work=$(mktemp -d)
pids=()
cleanup() {
    for p in "${pids[@]}"; do kill "$p" 2>/dev/null || true; done
    for p in "${pids[@]}"; do wait "$p" 2>/dev/null || true; done
    rm -rf "$work"
}
trap cleanup EXIT

mib() { awk -v k="$2:" '$1 == k { printf "%.1f", $2 / 1024 }' "/proc/$1/status"; }
# wait_line FILE PREFIX: the rest of the first line of FILE starting with PREFIX (60 s at most).
wait_line() {
    for _ in $(seq 600); do
        if line=$(grep -m1 "^$2" "$1" 2>/dev/null); then echo "${line#"$2"}"; return; fi
        sleep 0.1
    done
    echo "no '$2' line in $1:" >&2; cat "$1" >&2; exit 1
}

echo "| process | state | VmRSS MiB | VmHWM MiB |"
echo "|---|---|---|---|"

RUST_LOG=warn "$bin" sim --listen 127.0.0.1:0 >"$work/sim.log" 2>&1 &
sim=$!; pids+=("$sim")
wait_line "$work/sim.log" "gyro-server sim listening on " >/dev/null
sleep "$IDLE_SECONDS"
echo "| gyro-server sim | idle | $(mib $sim VmRSS) | $(mib $sim VmHWM) |"
kill "$sim"; wait "$sim" 2>/dev/null || true

RUST_LOG=warn "$bin" learner --listen 127.0.0.1:0 --http 127.0.0.1:0 --data "$work/data" \
    --max-runs "$RUNS" >"$work/learner.log" 2>&1 &
learner=$!; pids+=("$learner")
http=$(wait_line "$work/learner.log" "learner http listening on ")
wait_line "$work/learner.log" "dashboard: " >/dev/null
sleep "$IDLE_SECONDS"
echo "| gyro-server learner | idle | $(mib $learner VmRSS) | $(mib $learner VmHWM) |"

spec="{\"algo\":\"$ALGO\",\"dataset\":\"fl-noisy\",\"offline_steps\":1000000,\"settings\":{\"hidden\":\"$HIDDEN\",\"dataset_episodes\":$EPISODES,\"log_every\":10,\"eval_every\":1000000,\"checkpoint_every\":0}}"
for i in $(seq "$RUNS"); do
    curl -sf -X POST -H 'Content-Type: application/json' -d "$spec" "$http/api/runs" >/dev/null
done
# Wait until all of them train, then sample for SECONDS_RUNNING seconds.
for _ in $(seq 600); do
    running=$(curl -sf "$http/api/runs" | grep -o '"status":"running"' | wc -l)
    [ "$running" -ge "$RUNS" ] && break
    sleep 0.2
done
[ "$running" -ge "$RUNS" ] || { echo "only $running of $RUNS runs are running" >&2; exit 1; }
peak=0
for _ in $(seq "$SECONDS_RUNNING"); do
    sleep 1
    now=$(awk '$1 == "VmRSS:" { print $2 }' "/proc/$learner/status")
    [ "$now" -gt "$peak" ] && peak=$now
done
steps=$(curl -sf "$http/api/runs" | grep -o '"step":[0-9]*' | cut -d: -f2 | awk '{ s += $1 } END { print s + 0 }')
echo "| gyro-server learner | $RUNS × $ALGO $HIDDEN running ${SECONDS_RUNNING} s ($steps updates in all) | $(mib $learner VmRSS) (sampled peak $(awk -v k="$peak" 'BEGIN { printf "%.1f", k / 1024 }')) | $(mib $learner VmHWM) |"
for id in $(curl -sf "$http/api/runs" | grep -o '"id":"[^"]*"' | cut -d'"' -f4); do
    curl -sf -X POST "$http/api/runs/$id/stop" >/dev/null || true
done
