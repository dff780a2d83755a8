# Prometheus scrape config for Ray's metrics, egomono4d's included. Prometheus sees them as
# ray_egomono4d_frames_1_total, ray_egomono4d_clips_1_total{status}, ray_egomono4d_shards_1_total{status},
# ray_egomono4d_retries_1_total{unit}, ray_egomono4d_frames_per_second_1, ray_egomono4d_queue_depth_1{stage},
# ray_egomono4d_replicas_1{state}, ray_egomono4d_replica_busy_fraction_1{replica},
# ray_egomono4d_stage_latency_s_1_bucket{stage,le} (+ the training ones): docs/operations.md "Metrics";
# dashboard: deploy/grafana/egomono4d.json.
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
