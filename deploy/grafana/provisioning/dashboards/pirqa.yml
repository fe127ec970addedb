apiVersion: 1
providers:
  - name: pirqa
    folder: Pirqa
    type: file
    disableDeletion: true
    allowUiUpdates: false
    options:
      path: /var/lib/grafana/dashboards
