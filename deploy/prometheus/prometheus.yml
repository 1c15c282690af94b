# Prometheus configuration for the AtlasVLA policy service (used by deploy/docker-compose.yml).
#   promtool check config deploy/prometheus/prometheus.yml
global:
  scrape_interval: 5s
  evaluation_interval: 15s

# Alert rules (paths relative to this file); tests in alerts_test.yml (promtool test rules).
rule_files:
  - alerts.yml

# Send firing alerts to an Alertmanager:
# alerting:
#   alertmanagers:
#     - static_configs:
#         - targets: ["alertmanager:9093"]

scrape_configs:
  - job_name: atlasvla
    metrics_path: /metrics
    static_configs:
      - targets: ["atlasvla:9464"]
        labels:
          service: atlasvla-policy

  # In Kubernetes, discover pods annotated prometheus.io/scrape=true (see deploy/k8s/atlasvla.yaml); the job
  # name starts with "atlasvla" so that the alert rules and the dashboard's job variable find it.
  # - job_name: atlasvla-k8s
  #   kubernetes_sd_configs: [{role: pod}]
  #   relabel_configs:
  #     - source_labels: [__meta_kubernetes_pod_annotation_prometheus_io_scrape]
  #       action: keep
  #       regex: "true"
  #     - source_labels: [__address__, __meta_kubernetes_pod_annotation_prometheus_io_port]
  #       regex: ([^:]+)(?::\d+)?;(\d+)
  #       replacement: $1:$2
  #       target_label: __address__
  #     - source_labels: [__meta_kubernetes_pod_name]
  #       target_label: pod
