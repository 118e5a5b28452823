# Workers of an external sweep (`"execution": "external"`): an override file for
# deploy/docker-compose.yml. Each worker container trains one run of the sweep file,
# `gyro-server train --sweep /sweep/sweep.json --index I`, and reports it to the learner (claim,
# metric events, final report); see deploy/README.md, "Sweeps on a cluster".
#
#   export GYRO_SWEEP_FILE=$PWD/experiments/MY-SWEEP.json       # absolute path; external sweep
#   export GYRO_SWEEP_ID=$(docker-compose -f deploy/docker-compose.yml run --rm -T \
#       -v "$GYRO_SWEEP_FILE:/sweep.json:ro" gyroctl --json sweeps start /sweep.json | jq -r .id)
#   C="docker-compose -f deploy/docker-compose.yml -f deploy/docker-compose.sweep.yml"
#   $C up -d worker-0 worker-1                                   # runs 0 and 1
#   $C run --rm -T -e JOB_COMPLETION_INDEX=2 worker-0            # then run 2, and so on
#
# The images have no shell, so a container trains one index; a host loop gives each worker its
# own indices (worker-0 the even ones, worker-1 the odd ones):
#
#   for k in 0 1; do (for i in $(seq $k 2 $((RUNS - 1))); do
#       $C run --rm -T -e JOB_COMPLETION_INDEX=$i worker-$k; done) & done; wait
#
# The sweep file is mounted read-only: it must be the file the sweep was started from (the
# learner refuses a run whose spec differs). Run directories (checkpoints every
# `checkpoint_every` updates) are on the volume gyro-sweep-SWEEP_ID, at /data/runs/NAME/INDEX: a
# worker started again for the same index, in the same or a new container, resumes from its
# latest checkpoint and the learner drops what was measured after it. `restart: on-failure:3`
# does that for the `up` containers (a crash, an OOM kill: at most 3 times); `docker kill` or
# `stop` is not a failure to Docker, `docker start CONTAINER` resumes by hand.
#
# Variables: GYRO_SWEEP_FILE, GYRO_SWEEP_ID (required), GYRO_TOKEN (the learner's), GYRO_TAG,
# RUST_LOG, GYRO_WORKER_0_INDEX=0, GYRO_WORKER_1_INDEX=1 (the `up` containers' runs),
# GYRO_SWEEP_VOLUME_PREFIX=gyro-sweep (the volume's name is PREFIX-SWEEP_ID).

x-worker: &worker
  image: gyro-server:${GYRO_TAG:-local}
  # The online phase steps on the cluster's sims (offline-only runs never use them).
  command: ["train", "--sweep", "/sweep/sweep.json",
            "--sim", "http://sim-1:50051", "--sim", "http://sim-2:50051"]
  restart: on-failure:3
  environment: &worker-env
    GYRO_LEARNER_URL: http://learner:50052
    GYRO_SWEEP_ID: ${GYRO_SWEEP_ID:?set GYRO_SWEEP_ID to the id gyroctl sweeps start printed}
    GYRO_TOKEN: ${GYRO_TOKEN:?set GYRO_TOKEN}
    RUST_LOG: ${RUST_LOG:-info}
  volumes:
    - ${GYRO_SWEEP_FILE:?set GYRO_SWEEP_FILE to the sweep file (an absolute path)}:/sweep/sweep.json:ro
    # The image's /data (owned by the image's user, uid 10001) is the working directory.
    - sweep-work:/data
  # The image's HEALTHCHECK is the learner's; a worker serves nothing.
  healthcheck:
    disable: true
  depends_on:
    learner:
      condition: service_healthy

services:
  worker-0:
    <<: *worker
    environment:
      <<: *worker-env
      GYRO_WORKER: worker-0
      JOB_COMPLETION_INDEX: ${GYRO_WORKER_0_INDEX:-0}
  worker-1:
    <<: *worker
    environment:
      <<: *worker-env
      GYRO_WORKER: worker-1
      JOB_COMPLETION_INDEX: ${GYRO_WORKER_1_INDEX:-1}

volumes:
  # One volume per sweep, gyro-sweep-SWEEP_ID: runs/NAME/INDEX in it cannot be taken for a run
  # of another sweep started from the same file. It outlives `down -v` of the base file:
  # `docker volume rm gyro-sweep-SWEEP_ID` when its runs are done (the learner keeps their
  # events and reports).
  sweep-work:
    name: ${GYRO_SWEEP_VOLUME_PREFIX:-gyro-sweep}-${GYRO_SWEEP_ID}
