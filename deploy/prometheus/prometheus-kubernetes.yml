# Prometheus inside the Kubernetes cluster that runs deploy/k8s: every pod in the disastervc namespace
# annotated prometheus.io/scrape=true, scraped at prometheus.io/port and prometheus.io/path. The
# relabelling gives the same `service` and `process` target labels that file_sd gives local runs
# (prometheus.yml), so one dashboard and one rules file serve both. Needs a Prometheus built with
# Kubernetes service discovery (upstream's; Debian's is built without it) and RBAC to list/watch pods.
global:
  scrape_interval: 10s
  scrape_timeout: 5s
  evaluation_interval: 15s

rule_files:
  - rules.yml

scrape_configs:
  - job_name: disastervc-pods
    kubernetes_sd_configs:
      - role: pod
        namespaces:
          names: [disastervc]
    relabel_configs:
      - source_labels: [__meta_kubernetes_pod_annotation_prometheus_io_scrape]
        regex: "true"
        action: keep
      - source_labels: [__meta_kubernetes_pod_phase]
        regex: Pending|Succeeded|Failed
        action: drop
      - source_labels: [__meta_kubernetes_pod_annotation_prometheus_io_path]
        regex: (.+)
        target_label: __metrics_path__
      - source_labels: [__address__, __meta_kubernetes_pod_annotation_prometheus_io_port]
        regex: ([^:]+)(?::\d+)?;(\d+)
        replacement: $1:$2
        target_label: __address__
      # the same target labels as file_sd gives local runs, so one dashboard serves both
      - source_labels: [__meta_kubernetes_pod_label_app_kubernetes_io_component]
        target_label: service
      - source_labels: [__meta_kubernetes_pod_name]
        target_label: process
      - source_labels: [__meta_kubernetes_namespace]
        target_label: namespace
      - source_labels: [__meta_kubernetes_pod_node_name]
        target_label: node
