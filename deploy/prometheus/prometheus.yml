# Prometheus configuration of the compose cluster (deploy/docker-compose.yml): the learner's
# /metrics (runs, steps, latest metric values) every 5 s, and Prometheus itself.
global:
  scrape_interval: 15s
  evaluation_interval: 15s

scrape_configs:
  - job_name: gyro-learner
    scrape_interval: 5s
    metrics_path: /metrics
    static_configs:
      - targets: ["learner:8080"]
  - job_name: prometheus
    static_configs:
      - targets: ["localhost:9090"]
