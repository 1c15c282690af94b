# Prometheus scrape configuration for the AtlasVLA policy service (used by deploy/docker-compose.yml).
global:
  scrape_interval: 5s
  evaluation_interval: 15s

scrape_configs:
  - job_name: atlasvla
    metrics_path: /metrics
    static_configs:
      - targets: ["atlasvla:9464"]
        labels:
          service: atlasvla-policy

  # In Kubernetes, discover pods annotated prometheus.io/scrape=true (see deploy/k8s/atlasvla.yaml):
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
