# Configuration of the learner and the sims, as environment variables (see deploy/README.md).
# After a change: kubectl -n gyro rollout restart deployment/learner statefulset/sim
# (runs are interrupted on SIGTERM and resume from their last checkpoint).
apiVersion: v1
kind: ConfigMap
metadata:
  name: gyro-config
data:
  # One URL per sim pod: the StatefulSet's stable names sim-0.sim, sim-1.sim, … (through the
  # headless Service). Keep in step with sim.yaml's replicas.
  GYRO_SIMS: "http://sim-0.sim:50051,http://sim-1.sim:50051"
  GYRO_MAX_RUNS: "2"
  GYRO_SIM_BATCH_THREADS: "1"
  RUST_LOG: "info"
