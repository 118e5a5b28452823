# The gyro local cluster: one learner (gRPC, HTTP API and dashboard), two simulator servers and
# Prometheus. Images: deploy/build-images.sh (no registry needed) or deploy/Dockerfile.
#
#   export GYRO_TOKEN=$(openssl rand -hex 16)      # required: mutating calls need it
#   deploy/build-images.sh --build
#   docker-compose -f deploy/docker-compose.yml up -d   # or: docker compose -f … up -d
#
# Dashboard: http://127.0.0.1:8080/ (GYRO_HTTP_PORT), learner gRPC 127.0.0.1:50052
# (GYRO_GRPC_PORT), Prometheus http://127.0.0.1:9090/ (GYRO_PROMETHEUS_PORT); published on the
# host's loopback only. gyroctl inside the cluster network:
#   docker-compose -f deploy/docker-compose.yml run --rm gyroctl runs list
# More sim servers: deploy/docker-compose.sims.yml (see deploy/README.md).
#
# Configuration (environment variables of this file, with their defaults):
#   GYRO_TAG=local  GYRO_TOKEN (required)  GYRO_SIMS=http://sim-1:50051,http://sim-2:50051
#   GYRO_MAX_RUNS=2  GYRO_SIM_BATCH_THREADS=1  RUST_LOG=info
#   GYRO_HTTP_PORT=8080  GYRO_GRPC_PORT=50052  GYRO_PROMETHEUS_PORT=9090

x-sim: &sim
  image: gyro-server:${GYRO_TAG:-local}
  command: ["sim"]
  restart: unless-stopped
  environment:
    GYRO_SIM_LISTEN: 0.0.0.0:50051
    GYRO_SIM_BATCH_THREADS: ${GYRO_SIM_BATCH_THREADS:-1}
    RUST_LOG: ${RUST_LOG:-info}
  healthcheck:
    test: ["CMD", "/usr/local/bin/gyro-server", "health", "--grpc", "http://127.0.0.1:50051", "--timeout", "2"]
    interval: 3s
    timeout: 3s
    start_period: 5s
    retries: 3

services:
  sim-1:
    <<: *sim
  sim-2:
    <<: *sim

  learner:
    image: gyro-server:${GYRO_TAG:-local}
    command: ["learner"]
    restart: unless-stopped
    environment:
      GYRO_LEARNER_LISTEN: 0.0.0.0:50052
      GYRO_HTTP: 0.0.0.0:8080
      GYRO_DATA: /data
      GYRO_SIMS: ${GYRO_SIMS:-http://sim-1:50051,http://sim-2:50051}
      GYRO_MAX_RUNS: ${GYRO_MAX_RUNS:-2}
      GYRO_TOKEN: ${GYRO_TOKEN:?set GYRO_TOKEN, e.g. to the output of openssl rand -hex 16}
      RUST_LOG: ${RUST_LOG:-info}
    volumes:
      - gyro-data:/data
    ports:
      - "127.0.0.1:${GYRO_HTTP_PORT:-8080}:8080"
      - "127.0.0.1:${GYRO_GRPC_PORT:-50052}:50052"
    depends_on:
      sim-1:
        condition: service_healthy
      sim-2:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "/usr/local/bin/gyro-server", "health", "--http", "http://127.0.0.1:8080", "--grpc", "http://127.0.0.1:50052", "--timeout", "2"]
      interval: 3s
      timeout: 3s
      start_period: 10s
      retries: 3
    # Runs are interrupted on SIGTERM and resume from their last checkpoint at the next start.
    stop_grace_period: 30s

  prometheus:
    image: gyro-prometheus:${GYRO_TAG:-local}
    restart: unless-stopped
    volumes:
      - prometheus-data:/prometheus
    ports:
      - "127.0.0.1:${GYRO_PROMETHEUS_PORT:-9090}:9090"
    depends_on:
      learner:
        condition: service_healthy

  # A client in the cluster network, not started by `up`:
  #   docker-compose -f deploy/docker-compose.yml run --rm gyroctl runs start --algo td3 …
  gyroctl:
    image: gyroctl:${GYRO_TAG:-local}
    profiles: ["tools"]
    environment:
      GYRO_LEARNER: http://learner:50052
      GYRO_TOKEN: ${GYRO_TOKEN:?set GYRO_TOKEN}
    depends_on:
      learner:
        condition: service_healthy

volumes:
  gyro-data:
  prometheus-data:
