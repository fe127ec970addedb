# Prometheus for the docker-compose stack: the API and every worker expose /metrics.
# Job and team ids are never labels; queue depth is read from Redis by each exporter (take
# the max over instances in queries).
global:
  scrape_interval: 15s
  evaluation_interval: 15s

rule_files:
  - /etc/prometheus/alerts.yml

# the alerts of alerts.yml go to Alertmanager (deploy/alertmanager.yml), which routes them
alerting:
  alertmanagers:
    - static_configs:
        - targets: ["alertmanager:9093"]

scrape_configs:
  - job_name: api
    metrics_path: /metrics
    static_configs:
      - targets: ["api:8000"]

  - job_name: projector
    static_configs:
      - targets: ["projector:9101"]

  - job_name: inferencer
    static_configs:
      - targets: ["inferencer:9101", "inferencer-cpu:9101"]

  - job_name: trainer
    static_configs:
      - targets: ["trainer:9101", "trainer-gpu:9101", "trainer-multigpu:9101"]

  - job_name: beat
    static_configs:
      - targets: ["beat:9101"]

  - job_name: alertmanager
    static_configs:
      - targets: ["alertmanager:9093"]

  - job_name: prometheus
    static_configs:
      - targets: ["127.0.0.1:9090"]
