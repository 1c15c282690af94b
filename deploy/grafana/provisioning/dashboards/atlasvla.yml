apiVersion: 1
providers:
  - name: atlasvla
    folder: AtlasVLA
    type: file
    disableDeletion: false
    updateIntervalSeconds: 30
    options:
      path: /var/lib/grafana/dashboards
