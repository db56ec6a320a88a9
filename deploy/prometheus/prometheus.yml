# Prometheus for `dvc-cluster up` runs on this host (the Kubernetes deployment's scrape config is
# prometheus-kubernetes.yml beside this file). file_sd reads the coordinator's
# RUN_DIR/prometheus_targets.json, which lists every process with `service` and `process` labels.
#   prometheus --config.file=deploy/prometheus/prometheus.yml --storage.tsdb.path=/tmp/dvc-prometheus
# Relative paths are relative to this file. Check: `promtool check config deploy/prometheus/prometheus.yml`.
global:
  scrape_interval: 5s  # runs are short and progress fast; 5 s resolves env steps/s well
  scrape_timeout: 4s
  evaluation_interval: 15s

rule_files:
  - rules.yml

scrape_configs:
  - job_name: disastervc-local
    file_sd_configs:
      - files:
          - ../../runs/main/prometheus_targets.json   # `make run`
          - ../../runs/train/prometheus_targets.json  # `dvc-cluster up` without --run-dir
          - targets/*.json                            # symlinks to any other run's file
        # file_sd also watches for changes; the re-read covers runs created after Prometheus started
        refresh_interval: 30s
