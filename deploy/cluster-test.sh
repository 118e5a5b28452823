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
#  6. an external sweep (4 runs: BC with a short online phase on the sims, TRQAM offline; 2
#     seeds) started with `gyroctl sweeps start`, trained by two worker containers
#     (deploy/docker-compose.sweep.yml: worker-0 the even indices, worker-1 the odd ones):
#     refuses a worker with a wrong token and one of an unknown sweep; kills worker-1 in the
#     middle of its run (the run stays `running` with worker-1), starts the container again (it
#     resumes from its checkpoint on the sweep's volume: `resumes` = 1, the learner drops the
#     events after the checkpoint, the run finishes with every event once); then every run is
#     finished and reported, split between the two workers, and the comparison table is full;
#  7. tears everything down (containers, network, volumes, its images), also on failure.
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
# With the sweep workers (needs GYRO_SWEEP_FILE and GYRO_SWEEP_ID, set by step 6).
compose_sweep() {
    t 120 "${compose_cmd[@]}" -p "$project" -f deploy/docker-compose.yml \
        -f deploy/docker-compose.sweep.yml "$@" </dev/null
}
cid() { compose ps -q "$1"; }
sweep_tmp=
worker0_pid=

cleanup() {
    local rc=$?
    trap - EXIT INT TERM
    exec 1>&3 2>&3
    if [ "$rc" != 0 ]; then
        log "failed (exit $rc); logs of the cluster:"
        compose logs --no-color --tail=40 2>&1 || true
        for f in "${sweep_tmp:-/nonexistent}"/worker-*.log; do
            [ -f "$f" ] && { echo "--- $(basename "$f")"; tail -n 20 "$f"; }
        done
        [ -z "${w1:-}" ] || { echo "--- $w1"; t 10 docker logs --tail 20 "$w1" 2>&1; } || true
    fi
    log "tearing down project $project"
    if [ -n "$worker0_pid" ]; then
        kill "$worker0_pid" 2>/dev/null || true
        wait "$worker0_pid" 2>/dev/null || true
    fi
    if [ -n "${GYRO_SWEEP_ID:-}" ]; then
        compose_sweep down -v --remove-orphans >/dev/null 2>&1 || true
        t 30 docker volume rm -f "$GYRO_SWEEP_VOLUME_PREFIX-$GYRO_SWEEP_ID" >/dev/null 2>&1 || true
    fi
    compose down -v --remove-orphans >/dev/null 2>&1 || true
    [ -z "$sweep_tmp" ] || rm -rf "$sweep_tmp"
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
# fields_of RUN FIELD…: fields of a run, space-separated (use as f=$(fields_of …)).
fields_of() {
    local body id=$1
    shift
    body=$(api "/api/runs/$id") || fail "GET /api/runs/$id failed"
    python3 -c '
import json, sys
r = json.loads(sys.argv[1])
print(*(r[k] for k in sys.argv[2:]))' "$body" "$@"
}
# run_fields FIELD…: fields of the TD3 run.
run_fields() { fields_of "$run_id" "$@"; }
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

# 6. An external sweep: its runs are trained by worker containers, not by the learner. 4 runs
# (index i: BC for even i, TRQAM for odd i, seed i/2): BC has a 300-step online phase, stepped
# on sim-1 and sim-2 (the workers' --sim); TRQAM trains 3000 updates offline (≈ 15 s alone
# here), a checkpoint every 250, so that a worker can be killed in the middle of it.
sweep_tmp=$(mktemp -d)
chmod 755 "$sweep_tmp"
cat >"$sweep_tmp/sweep.json" <<'JSON'
{
  "name": "cluster-test",
  "description": "deploy/cluster-test.sh: BC (300 online steps on the sims) and TRQAM offline, 2 seeds, trained by two workers",
  "base": {
    "dataset": "fl-noisy",
    "offline_steps": 3000,
    "settings": {
      "dataset_episodes": 200, "hidden": "16x2", "pretrain_steps": 50, "eval_every": 500,
      "eval_trials": 10, "final_eval_trials": 20, "log_every": 20, "checkpoint_every": 250
    }
  },
  "runs": [
    {"algo": "bc", "online_steps": 300},
    {"algo": "trqam", "settings": {"critic_hidden": "16x2"}}
  ],
  "grid": {"seed": [0, 1]},
  "execution": "external"
}
JSON
chmod 644 "$sweep_tmp/sweep.json"
export GYRO_SWEEP_FILE=$sweep_tmp/sweep.json GYRO_SWEEP_VOLUME_PREFIX=$project-sweep
out=$(compose run --rm -T -v "$GYRO_SWEEP_FILE:/sweep.json:ro" gyroctl --json sweeps start /sweep.json \
    2>/dev/null) || fail "gyroctl sweeps start: $out"
sweep_runs=$(python3 -c '
import json, sys
s = json.loads(sys.argv[1])
assert s["execution"] == "external" and s["status"] == "queued", s
print(s["id"], *(r["id"] for r in s["runs"]))' "$out") || fail "unexpected sweep: $out"
read -r sweep_id r0 r1 r2 r3 extra <<<"$sweep_runs"
[ -n "$r3" ] && [ -z "$extra" ] || fail "the sweep's runs are not 4: $sweep_runs"
export GYRO_SWEEP_ID=$sweep_id
log "sweep $sweep_id started (external; runs $r0 $r1 $r2 $r3); run directories on volume $GYRO_SWEEP_VOLUME_PREFIX-$sweep_id"

# Bad input: the learner refuses both workers at their claim, and the run does not change.
rc=0
bad=$(compose_sweep run --rm -T -e GYRO_TOKEN=not-the-token -e JOB_COMPLETION_INDEX=0 worker-0 2>&1) || rc=$?
[ "$rc" = 3 ] || fail "a worker with a wrong token exited $rc (3: refused for good): $bad"
grep -q "cannot claim run 0 of $sweep_id" <<<"$bad" && grep -qiE "unauthenticated|authentication credentials" <<<"$bad" ||
    fail "a worker with a wrong token did not say UNAUTHENTICATED: $bad"
log "a worker with a wrong token exits $rc: $(grep -m1 '^error:' <<<"$bad" || tail -1 <<<"$bad")"
rc=0
bad=$(compose_sweep run --rm -T -e GYRO_SWEEP_ID=sweep-999 -e JOB_COMPLETION_INDEX=0 worker-0 2>&1) || rc=$?
[ "$rc" = 3 ] || fail "a worker of an unknown sweep exited $rc (3: refused for good): $bad"
grep -qiE "not.?found" <<<"$bad" && grep -q 'no sweep `sweep-999`' <<<"$bad" ||
    fail "a worker of an unknown sweep did not say NOT_FOUND: $bad"
log "a worker of an unknown sweep exits $rc: $(grep -m1 '^error:' <<<"$bad" || tail -1 <<<"$bad")"
f=$(fields_of "$r0" status worker resumes)
[ "$f" = "queued None 0" ] || fail "run $r0 after two refused claims: $f (status worker resumes)"

# worker-0: indices 0 and 2, a container each, one after the other (the images have no shell:
# the loop is here). Meanwhile worker-1 trains index 1, detached, to be killed.
(
    for i in 0 2; do
        rc=0
        compose_sweep run --rm -T -e JOB_COMPLETION_INDEX=$i worker-0 >"$sweep_tmp/worker-0-$i.log" 2>&1 || rc=$?
        echo "$rc" >"$sweep_tmp/worker-0-$i.rc"
        [ "$rc" = 0 ] || exit "$rc"
    done
) &
worker0_pid=$!
w1=$(compose_sweep run -d -e JOB_COMPLETION_INDEX=1 worker-1 2>/dev/null | tail -1)
t 10 docker inspect "$w1" >/dev/null 2>&1 || fail "no worker-1 container ($w1)"
log "workers started: worker-0 (indices 0 and 2, one after the other), worker-1 (index 1: container $w1)"

deadline=$((SECONDS + 90))
while :; do
    f=$(fields_of "$r1" status worker step)
    read -r status worker step <<<"$f"
    case "$status" in running|queued) ;; *) fail "run $r1 (index 1) is $status at step $step" ;; esac
    [ "$status" = running ] && [ "$step" -ge 1000 ] && break
    [ "$SECONDS" -lt "$deadline" ] || fail "run $r1 (index 1) at step $step ($status) after 90 s"
    sleep 0.5
done
[ "$worker" = worker-1 ] || fail "run $r1 (index 1) is trained by $worker, not worker-1"
t 20 docker kill "$w1" >/dev/null
t 60 docker wait "$w1" >/dev/null || true
killed=$(fields_of "$r1" step)
log "killed worker-1 (docker kill) at step $killed of run $r1 (index 1)"
sleep 3
f=$(fields_of "$r1" status worker step)
read -r status worker step <<<"$f"
[ "$status" = running ] && [ "$worker" = worker-1 ] && [ "$step" = "$killed" ] ||
    fail "3 s after the kill run $r1 is $status with worker $worker at step $step"
state=$(t 10 docker inspect -f '{{.State.Status}}, exit code {{.State.ExitCode}}' "$w1")
log "3 s later: run $r1 is still $status with worker $worker at step $step (the container: $state; nothing else claims the run)"

t 30 docker start "$w1" >/dev/null
deadline=$((SECONDS + 60))
until f=$(fields_of "$r1" resumes) && [ "$f" -ge 1 ]; do
    [ "$SECONDS" -lt "$deadline" ] || fail "the restarted worker-1 did not claim $r1 again within 60 s"
    sleep 0.5
done
claim=$(compose logs --no-color learner 2>/dev/null | grep "external run claimed" | grep "$r1" | tail -1)
resumed_from=$(grep -o 'resume_step=Some([0-9]*)' <<<"$claim" | grep -o '[0-9][0-9]*' || true)
dropped=$(grep -o 'dropped=[0-9]*' <<<"$claim" | cut -d= -f2 || true)
[ -n "$resumed_from" ] || fail "the learner logged no claim of $r1 with resume_step=Some(N): $claim"
# The run's step is its latest reported event (one every 20 updates) and a checkpoint is written
# after the events before it are reported, so the checkpoint lies at most 19 updates past that
# step (killed at 1240 with step-1250 on the volume: nothing lost) and at most 250 before it.
[ "$resumed_from" -gt 0 ] && [ $((resumed_from - killed)) -lt 20 ] && [ $((killed - resumed_from)) -lt 270 ] ||
    fail "worker-1 resumed $r1 from step $resumed_from, killed at step $killed (a checkpoint every 250, events every 20)"
log "started worker-1's container again: it resumed $r1 from its checkpoint step-$resumed_from on the volume; the learner dropped the ${dropped:-?} events measured after it (resumes=$f)"
rc=$(t 120 docker wait "$w1") || fail "worker-1 (index 1) did not end within 120 s of its restart"
[ "$rc" = 0 ] || { t 10 docker logs --tail 20 "$w1" >&3 2>&1; fail "worker-1 (index 1) exited $rc after its restart"; }
f=$(fields_of "$r1" status resumes)
[ "$f" = "finished 1" ] || fail "run $r1 after its resumed worker ended: $f (status resumes)"
# Every event once: those measured after the checkpoint were dropped, then measured again.
api "/api/runs/$r1/metrics?key=train/bc_loss&limit=100000" | python3 -c '
import json, sys
steps = [e["step"] for e in json.load(sys.stdin)["events"]]
assert steps == list(range(20, 3001, 20)), f"{len(steps)} events at steps {steps[:4]}…{steps[-4:]}"
' || fail "run $r1's train/bc_loss events are not steps 20, 40, …, 3000, each once"
log "run $r1 finished after one resume; its train/bc_loss events are steps 20, 40, …, 3000, each once"

rc=0
compose_sweep run --rm -T -e JOB_COMPLETION_INDEX=3 worker-1 >"$sweep_tmp/worker-1-3.log" 2>&1 || rc=$?
[ "$rc" = 0 ] || { tail -20 "$sweep_tmp/worker-1-3.log" >&3; fail "worker-1 (index 3) exited $rc"; }
rc=0
wait "$worker0_pid" || rc=$?
worker0_pid=
for i in 0 2; do
    [ "$(cat "$sweep_tmp/worker-0-$i.rc" 2>/dev/null)" = 0 ] ||
        { tail -20 "$sweep_tmp/worker-0-$i.log" >&3 2>/dev/null; fail "worker-0 (index $i) failed (its loop exited $rc)"; }
    grep -q "remote environment connected.*2/2 sim servers up" "$sweep_tmp/worker-0-$i.log" ||
        fail "worker-0 (index $i: BC with an online phase) did not step on both sims"
done
log "worker-0 trained indices 0 and 2 (their online phases on sim-1 and sim-2), worker-1 index 3"

# The sweep: every run finished and reported, by the worker of its index's parity; the
# comparison has every method's success rate over both seeds.
api "/api/sweeps/$sweep_id" >"$sweep_tmp/sweep.final.json" || fail "GET /api/sweeps/$sweep_id"
python3 - "$sweep_tmp/sweep.final.json" >&3 <<'PY' || fail "the finished sweep is not what it should be"
import json, sys
s = json.load(open(sys.argv[1]))
assert s["status"] == "finished" and s["counts"]["finished"] == 4, (s["status"], s["counts"])
split = {}
for i, r in enumerate(s["runs"]):
    assert r["external"] and r["status"] == "finished", r
    assert r["worker"] == f"worker-{i % 2}", (i, r["worker"])
    assert r["final_success_rate"] is not None, r
    assert r["resumes"] == (1 if i == 1 else 0), (i, r["resumes"])
    split.setdefault(r["worker"], []).append(f"{i} ({r['spec']['algo']}, {r['id']}, resumes {r['resumes']})")
c = s["comparison"]
methods = [m["label"] for m in c["methods"]]
assert len(methods) == 2 and all(m["reported"] == 2 for m in c["methods"]), c["methods"]
row = next(r for r in c["rows"] if r["metric"].startswith("success"))
for (theta, _), cell in zip(row["values"], row["cells"]):
    assert theta["n"] == theta["of"] == 2 and "—" not in cell and "/2)" not in cell, row
for w, runs in sorted(split.items()):
    print(f"    {w}: indices {'; '.join(runs)}")
print(f"    comparison, {row['metric']}: " + "; ".join(f"{m}: {c}" for m, c in zip(methods, row["cells"])))
PY
log "sweep $sweep_id finished: 4 runs reported, split between worker-0 and worker-1; every method's success rate is in its comparison"
log "PASS"
