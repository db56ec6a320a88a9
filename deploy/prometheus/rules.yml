# Recording and alerting rules over the dvc_ metrics (common/telemetry/metrics.py and the services).
# Check with `promtool check rules deploy/prometheus/rules.yml`.
groups:
  - name: disastervc-recording
    rules:
      - record: job:dvc_env_steps:rate1m
        expr: sum by (job) (rate(dvc_env_steps_total[1m]))
      - record: job:dvc_learner_updates:rate1m
        expr: sum by (job) (rate(dvc_learner_updates_total[1m]))
      - record: job:dvc_learner_transitions:rate1m
        expr: sum by (job) (rate(dvc_learner_transitions_total[1m]))
      - record: job:dvc_learner_policy_lag_versions:p90_5m
        expr: histogram_quantile(0.9, sum by (job, le) (rate(dvc_learner_policy_lag_versions_bucket[5m])))
      - record: job:dvc_weight_broadcast_latency_seconds:p50_5m
        expr: histogram_quantile(0.5, sum by (job, le) (rate(dvc_weight_broadcast_latency_seconds_bucket[5m])))
      - record: job:dvc_weight_broadcast_latency_seconds:p99_5m
        expr: histogram_quantile(0.99, sum by (job, le) (rate(dvc_weight_broadcast_latency_seconds_bucket[5m])))
      - record: job:dvc_messages_rejected:rate5m
        expr: sum by (job, service, reason) (rate(dvc_messages_rejected_total[5m]))

  - name: disastervc-alerts
    rules:
      - alert: DisasterVCLearnerStalled
        # changes() == 0: the update counter has not moved in 5 minutes (a resumed learner's counter
        # starts at its checkpoint's count, so a restart alone does not look like progress)
        expr: changes(dvc_learner_updates_total[5m]) == 0
        for: 1m
        labels:
          severity: critical
        annotations:
          summary: "DisasterVC learner {{ $labels.process }} made no update for 5 minutes"
          description: >-
            Check that the replay is receiving trajectories (dvc_trajectory_batches_received_total)
            and serving batches (dvc_replay_batches_served_total), and the learner's log.

      - alert: DisasterVCLearnerDown
        expr: up{service="learner"} == 0
        for: 2m
        labels:
          severity: critical
        annotations:
          summary: "DisasterVC learner {{ $labels.process }} /metrics has not answered for 2 minutes"

      - alert: DisasterVCActorsLagging
        # versions between the weights a batch was collected with and the learner's current ones
        expr: job:dvc_learner_policy_lag_versions:p90_5m > 8
        for: 10m
        labels:
          severity: warning
        annotations:
          summary: "DisasterVC policy lag p90 is {{ $value }} versions (job {{ $labels.job }})"
          description: >-
            Actors act on stale weights: weight broadcasts are slow or lost, or the replay replays
            old batches. V-trace corrects for lag, but learning slows down as it grows.

      - alert: DisasterVCActorBehind
        expr: max by (job, process, actor) (dvc_actor_policy_lag_versions) > 5
        for: 5m
        labels:
          severity: warning
        annotations:
          summary: "Actor {{ $labels.actor }} acts {{ $value }} weight versions behind the newest it saw"

      - alert: DisasterVCMessagesRejected
        # a rejection means a peer sent something that did not decode: version skew or a bug
        expr: job:dvc_messages_rejected:rate5m > 0.01
        for: 5m
        labels:
          severity: warning
        annotations:
          summary: "{{ $labels.service }} rejects {{ $value }} messages/s (reason {{ $labels.reason }})"

      - alert: DisasterVCReplayDroppingBatches
        # evicted before their b_K uses: the learner cannot keep up with the actors
        expr: >-
          sum by (job) (rate(dvc_replay_batches_dropped_total[10m]))
          > 0.5 * sum by (job) (rate(dvc_trajectory_batches_received_total[10m]))
        for: 15m
        labels:
          severity: info
        annotations:
          summary: "The replay evicts more than half its batches unused (job {{ $labels.job }})"
