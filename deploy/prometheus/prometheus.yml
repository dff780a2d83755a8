# Prometheus scrape config for Ray's metrics (ray.util.metrics of egomono4d included:
# egomono4d_frames_total, egomono4d_clips_total{status}, egomono4d_shards_total{status},
# egomono4d_frames_per_second, egomono4d_queue_depth{stage}, egomono4d_stage_latency_s{stage},
# egomono4d_replica_busy_fraction{replica}).
global:
  scrape_interval: 15s
  evaluation_interval: 15s
scrape_configs:
  # Local / VM clusters: Ray writes the targets of every node's metrics agent here.
  - job_name: ray
    file_sd_configs:
      - files: ["/tmp/ray/prom_metrics_service_discovery.json"]
  # KubeRay: pods annotated prometheus.io/scrape=true (deploy/kuberay/*.yaml).
  - job_name: ray-kubernetes
    kubernetes_sd_configs:
      - role: pod
    relabel_configs:
      - source_labels: [__meta_kubernetes_pod_label_app]
        regex: egomono4d
        action: keep
      - source_labels: [__meta_kubernetes_pod_annotation_prometheus_io_scrape]
        regex: "true"
        action: keep
      - source_labels: [__address__, __meta_kubernetes_pod_annotation_prometheus_io_port]
        regex: ([^:]+)(?::\d+)?;(\d+)
        replacement: $1:$2
        target_label: __address__
      - source_labels: [__meta_kubernetes_pod_label_ray_node_type]
        target_label: ray_node_type
