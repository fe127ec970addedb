# Alert rules for the compose stack (loaded by deploy/prometheus.yml). Prometheus sends them to
# the compose file's Alertmanager, which routes them by severity (deploy/alertmanager.yml);
# they also show at http://127.0.0.1:9090/alerts.
groups:
  - name: pirqa
    rules:
      - alert: PirqaJobFailureRateHigh
        # more than a quarter of the jobs that finished in the last 30 minutes failed
        expr: |
          sum(rate(pirqa_jobs_finished_total{status="failed"}[30m]))
            / clamp_min(sum(rate(pirqa_jobs_finished_total[30m])), 1e-9) > 0.25
        for: 15m
        labels: {severity: warning}
        annotations:
          summary: "{{ $value | humanizePercentage }} of Pirqa jobs failed over 30 minutes"

      - alert: PirqaQueueStalled
        # messages wait and no job of any kind succeeded for half an hour
        expr: |
          max(pirqa_queue_depth) > 0
            and on() (time() - max(pirqa_job_last_success_timestamp_seconds)) > 1800
        for: 10m
        labels: {severity: critical}
        annotations:
          summary: "Pirqa jobs are queued but none finished for 30 minutes"

      - alert: PirqaWorkerDown
        # every instance of a service is down (the GPU and CPU variants of the inferencer and
        # the trainer are scraped together: one of each pair is not running by design)
        expr: max by (job) (up{job=~"api|projector|inferencer|trainer|beat"}) == 0
        for: 5m
        labels: {severity: critical}
        annotations:
          summary: "No {{ $labels.job }} of Pirqa answers its /metrics"

      - alert: PirqaDiskFillingUp
        # Prometheus's own data volume as a proxy for the host's disk (no node exporter)
        expr: |
          predict_linear(prometheus_tsdb_storage_blocks_bytes[6h], 24 * 3600)
            > 0.9 * (prometheus_tsdb_retention_limit_bytes > 0)
        for: 30m
        labels: {severity: warning}
        annotations:
          summary: "Prometheus' storage will pass 90 % of its limit within a day"
