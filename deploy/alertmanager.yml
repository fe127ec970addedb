# Alertmanager for the compose stack: routes the alerts of deploy/alerts.yml (sent by
# Prometheus) to one webhook, PIRQA_ALERT_WEBHOOK_URL (docker-compose.yml writes it to
# /tmp/webhook-url at start: the URL carries the receiver's token and stays out of this file).
# Add receivers (email, a pager) beside it and route severities to them.
global:
  resolve_timeout: 5m

route:
  receiver: pirqa-webhook
  # one notification per alert and service ("No projector answers"), not one per instance
  group_by: [alertname, job]
  group_wait: 30s
  group_interval: 5m
  repeat_interval: 4h
  routes:
    - matchers: ['severity="critical"']
      receiver: pirqa-webhook
      repeat_interval: 1h
    - matchers: ['severity="warning"']
      receiver: pirqa-webhook
      repeat_interval: 12h

receivers:
  - name: pirqa-webhook
    webhook_configs:
      - url_file: /tmp/webhook-url
        send_resolved: true
