#!/usr/bin/env bash
# End-to-end test of the compose cluster (deploy/docker-compose.yml) on this machine's Docker:
#
#  1. builds the images from the release binaries (deploy/build-images.sh; `--build` builds
#     them first) under a tag of its own;
#  2. `compose up -d` under a project name of its own, on free host ports, waits for health;
#  3. starts an online TD3 run with gyroctl (the gyroctl image, inside the cluster network) and
#     sees metrics arrive (HTTP API, the learner's /metrics, Prometheus's scrape);
#  4. stops sim-1 and sees the run go on (its step keeps increasing, the learner logs the
#     failover), then starts sim-1 again;
#  5. restarts the learner container and sees the run resume from the volume (`resumes` = 1,
#     its step goes on from the last checkpoint) and train on, then stops it with gyroctl;
#  6. tears everything down (containers, network, volumes, its images), also on failure.
#
#   deploy/cluster-test.sh [--build] [--keep-images]
#
# Time limit: GYRO_CLUSTER_TEST_LIMIT seconds for all of it (default 420); every docker call has
# its own timeout as well. Needs docker with `docker compose` or docker-compose, curl, python3.
set -euo pipefail
cd "$(dirname "$0")/.."

limit=${GYRO_CLUSTER_TEST_LIMIT:-420}
if [ -z "${GYRO_CLUSTER_TEST_INNER:-}" ]; then
    # The whole test under one time limit; on expiry the inner script gets SIGTERM and cleans up.
    export GYRO_CLUSTER_TEST_INNER=1
    # The docker commands below run under `timeout --foreground` in the script's process group,
    # so the signal stops the one running at once; the cleanup then gets up to 90 s.
    exec timeout --kill-after=90 "$limit" "$0" "$@"
fi

build=
keep_images=0
for a in "$@"; do
    case "$a" in
        --build) build=--build ;;
        --keep-images) keep_images=1 ;;
        *) echo "unknown option: $a" >&2; exit 2 ;;
    esac
done

start=$SECONDS
# Progress goes to fd 3 (the script's stderr): a trap runs with the redirections of the command it
# interrupted, which may point at /dev/null.
exec 3>&2
log() { printf '[cluster-test %3ds] %s\n' "$((SECONDS - start))" "$*" >&3; }
fail() { log "FAIL: $*"; exit 1; }

if docker compose version >/dev/null 2>&1; then
    compose_cmd=(docker compose)
else
    compose_cmd=(docker-compose)
fi
project=gyroct$$
tag=ct-$$
export GYRO_TAG=$tag
GYRO_TOKEN=$(python3 -c 'import secrets; print(secrets.token_hex(16))')
export GYRO_TOKEN
read -r GYRO_HTTP_PORT GYRO_GRPC_PORT GYRO_PROMETHEUS_PORT < <(python3 - <<'EOF'
import socket
socks = [socket.socket() for _ in range(3)]
for s in socks:
    s.bind(("127.0.0.1", 0))
print(*(s.getsockname()[1] for s in socks))
EOF
)
export GYRO_HTTP_PORT GYRO_GRPC_PORT GYRO_PROMETHEUS_PORT
http=http://127.0.0.1:$GYRO_HTTP_PORT
prom=http://127.0.0.1:$GYRO_PROMETHEUS_PORT

t() { timeout --foreground "$@"; }
compose() { t 120 "${compose_cmd[@]}" -p "$project" -f deploy/docker-compose.yml "$@" </dev/null; }
cid() { compose ps -q "$1"; }

cleanup() {
    local rc=$?
    trap - EXIT INT TERM
    exec 1>&3 2>&3
    if [ "$rc" != 0 ]; then
        log "failed (exit $rc); logs of the cluster:"
        compose logs --no-color --tail=40 2>&1 || true
    fi
    log "tearing down project $project"
    compose down -v --remove-orphans >/dev/null 2>&1 || true
    if [ "$keep_images" = 0 ]; then
        t 60 docker rmi "gyro-server:$tag" "gyroctl:$tag" "gyro-prometheus:$tag" >/dev/null 2>&1 || true
    fi
    log "done in $((SECONDS - start)) s: $([ "$rc" = 0 ] && echo PASS || echo FAIL)"
    exit "$rc"
}
trap cleanup EXIT
trap 'log "interrupted (time limit ${limit}s or a signal)"; exit 124' INT TERM

# GET PATH on the learner's HTTP API, printed; fails on a non-2xx status.
api() { curl -fsS --max-time 5 "$http$1"; }
# run_fields FIELD…: fields of the run, space-separated (use as f=$(run_fields …)).
run_fields() {
    local body
    body=$(api "/api/runs/$run_id") || fail "GET /api/runs/$run_id failed"
    python3 -c '
import json, sys
r = json.loads(sys.argv[1])
print(*(r[k] for k in sys.argv[2:]))' "$body" "$@"
}
wait_healthy() { # SERVICE SECONDS
    local deadline=$((SECONDS + $2)) state
    while :; do
        state=$(t 10 docker inspect -f '{{.State.Health.Status}}' "$(cid "$1")" 2>/dev/null || echo missing)
        [ "$state" = healthy ] && return 0
        [ "$SECONDS" -lt "$deadline" ] || fail "$1 is not healthy after $2 s (state: $state)"
        sleep 1
    done
}

log "building images gyro-server:$tag gyroctl:$tag gyro-prometheus:$tag"
t 600 deploy/build-images.sh --tag "$tag" $build

log "compose up (project $project, ${compose_cmd[*]}; http $GYRO_HTTP_PORT, grpc $GYRO_GRPC_PORT, prometheus $GYRO_PROMETHEUS_PORT)"
compose up -d >/dev/null 2>&1 || { compose up -d; fail "compose up"; }
for s in sim-1 sim-2 learner; do wait_healthy "$s" 60; done
log "sim-1, sim-2 and learner are healthy"
[ "$(api /healthz)" != "" ] || fail "/healthz answered nothing"

# A POST without the token is refused.
code=$(curl -s -o /dev/null -w '%{http_code}' --max-time 5 -X POST -H 'content-type: application/json' \
    -d '{"algo":"td3","online_steps":10}' "$http/api/runs")
[ "$code" = 401 ] || fail "a POST without the token answered $code, not 401"

# An online TD3 run with a budget no machine finishes during the test (an idle 2-core machine
# does ≈ 1000 steps/s), checkpointing every 1000 steps: it steps on both sims (instances
# sharded across them); the test stops it at the end.
total=1000000
log "starting a TD3 run with gyroctl (online_steps=$total)"
out=$(compose run --rm -T gyroctl --json runs start --algo td3 --online-steps "$total" --seed 1 \
    --set hidden=32x2 --set batch_size=64 --set num_envs=8 --set warmup_steps=200 \
    --set eval_every=0 --set final_eval_trials=4 --set checkpoint_every=1000 --set log_every=50 \
    2>/dev/null) || fail "gyroctl runs start: $out"
run_id=$(python3 -c 'import json, sys; print(json.loads(sys.argv[1])["id"])' "$out")
log "run $run_id started"

# wait_step MIN SECONDS: until the run's step reaches MIN while it is running.
wait_step() {
    local deadline=$((SECONDS + $2)) status step
    while :; do
        f=$(run_fields status step)
        read -r status step <<<"$f"
        [ "$status" = running ] || [ "$status" = queued ] || fail "run is $status at step $step, waiting for step $1"
        [ "$step" -ge "$1" ] && { echo "$step"; return 0; }
        [ "$SECONDS" -lt "$deadline" ] || fail "run at step $step after $2 s, waiting for step $1"
        sleep 1
    done
}

step=$(wait_step 1500 60)
events=$(api "/api/runs/$run_id/metrics?limit=100000" | python3 -c 'import json, sys; print(len(json.load(sys.stdin)["events"]))')
[ "$events" -gt 0 ] || fail "no metric events stored"
metrics=$(api /metrics)
grep -q "gyro_run_step{run=\"$run_id\"" <<<"$metrics" || fail "/metrics has no gyro_run_step for $run_id"
log "metrics arrive: step $step, $events events in the store, gyro_run_step in /metrics"

# Prometheus scraped the learner (scrape interval 5 s).
deadline=$((SECONDS + 30))
until q=$(curl -fsS --max-time 5 "$prom/api/v1/query?query=gyro_run_step" 2>/dev/null) && grep -q "\"run\":\"$run_id\"" <<<"$q"; do
    [ "$SECONDS" -lt "$deadline" ] || fail "Prometheus has no gyro_run_step for $run_id after 30 s"
    sleep 1
done
log "Prometheus scraped gyro_run_step{run=\"$run_id\"}"

log "stopping sim-1"
compose stop -t 5 sim-1 >/dev/null 2>&1
f=$(run_fields status step)
read -r status before <<<"$f"
step=$(wait_step $((before + 1000)) 45)
log "run goes on without sim-1: step $before -> $step"
learner_logs=$(compose logs --no-color learner 2>/dev/null)
grep -q "sim server down" <<<"$learner_logs" ||
    fail "the learner did not log the failover (\"sim server down\")"
log "the learner logged the failover"
compose start sim-1 >/dev/null 2>&1
wait_healthy sim-1 30
log "sim-1 is back"

# Restart the learner: SIGTERM interrupts the run (it keeps its checkpoints on the volume), the
# new process resumes it from the newest one.
f=$(run_fields status step)
read -r status before <<<"$f"
log "restarting the learner at step $before"
compose restart -t 30 learner >/dev/null 2>&1
deadline=$((SECONDS + 60))
until f=$(curl -fsS --max-time 5 "$http/api/runs/$run_id" 2>/dev/null) && grep -q '"resumes":1' <<<"$f"; do
    [ "$SECONDS" -lt "$deadline" ] || fail "the learner did not come back with the run resumed within 60 s: $f"
    sleep 1
done
wait_healthy learner 60
f=$(run_fields status step resumes)
read -r status step resumes <<<"$f"
log "learner back: run $status at step $step, resumes=$resumes"
[ "$status" = running ] || [ "$status" = finished ] || fail "the resumed run is $status"
learner_logs=$(compose logs --no-color learner 2>/dev/null)
grep -q "resuming $run_id" <<<"$learner_logs" ||
    fail "the learner did not print \"resuming $run_id\""
# The step it resumed from (the learner's log line `resuming run=… step=N … checkpoint=…`) is a
# checkpoint on the volume, at most one checkpoint interval behind the interruption.
resumed_from=$(grep "resuming" <<<"$learner_logs" | grep "$run_id" |
    grep -o 'step=[0-9]*' | tail -1 | cut -d= -f2)
[ -n "$resumed_from" ] || fail "no 'resuming … step=N' line in the learner's log"
checkpoints=$(t 30 docker cp "$(cid learner):/data/runs/$run_id/checkpoints" - | tar -t |
    sed -n 's|^checkpoints/step-0*\([0-9][0-9]*\)/$|\1|p' | sort -n | tr '\n' ' ')
grep -qw "$resumed_from" <<<"$checkpoints" || fail "resumed from step $resumed_from, not a checkpoint on the volume ($checkpoints)"
[ "$resumed_from" -gt 0 ] && [ $((before - resumed_from)) -lt 1000 ] ||
    fail "resumed from step $resumed_from, interrupted near step $before"
[ "$step" -ge "$resumed_from" ] || fail "the resumed run is at step $step, before its checkpoint $resumed_from"
log "resumed from the volume: checkpoint step-$resumed_from (interrupted near step $before, now at $step)"

# Training goes on after the resume; then the run is stopped through gyroctl.
step=$(wait_step $((step + 500)) 60)
log "the resumed run trains on: step $step"
compose run --rm -T gyroctl runs stop "$run_id" >/dev/null 2>&1 || fail "gyroctl runs stop $run_id"
deadline=$((SECONDS + 60))
while :; do
    f=$(run_fields status step)
    read -r status step <<<"$f"
    case "$status" in
        stopped) break ;;
        running|queued) ;;
        *) fail "run ended $status at step $step, expected stopped" ;;
    esac
    [ "$SECONDS" -lt "$deadline" ] || fail "run not stopped 60 s after gyroctl runs stop (step $step)"
    sleep 1
done
log "run $run_id stopped at step $step after one resume"
log "PASS"
