# Unit tests of rules.yml: `promtool test rules deploy/prometheus/rules_test.yml` (tests/test_deploy.py runs it).
rule_files:
  - rules.yml

evaluation_interval: 1m

tests:
  - name: a learner whose update counter stops moving is stalled; one that updates is not
    interval: 1m
    input_series:
      - series: 'dvc_learner_updates_total{job="disastervc-local", service="learner", process="learner"}'
        values: '0+10x5 50x20'
      - series: 'dvc_learner_updates_total{job="disastervc-pods", service="learner", process="learner-0"}'
        values: '0+10x25'
    alert_rule_test:
      - eval_time: 4m
        alertname: DisasterVCLearnerStalled
        exp_alerts: []
      - eval_time: 15m
        alertname: DisasterVCLearnerStalled
        exp_alerts:
          - exp_labels:
              severity: critical
              job: disastervc-local
              service: learner
              process: learner
            exp_annotations:
              summary: "DisasterVC learner learner made no update for 5 minutes"
              description: >-
                Check that the replay is receiving trajectories (dvc_trajectory_batches_received_total)
                and serving batches (dvc_replay_batches_served_total), and the learner's log.

  - name: rejected messages alert per service and reason
    interval: 1m
    input_series:
      - series: 'dvc_messages_rejected_total{job="disastervc-pods", service="replay", process="replay-0", reason="bad_magic"}'
        values: '0+60x20'
      - series: 'dvc_messages_rejected_total{job="disastervc-pods", service="actor", process="actors-a", reason="bad_magic"}'
        values: '0x20'
    promql_expr_test:
      - expr: job:dvc_messages_rejected:rate5m
        eval_time: 10m
        exp_samples:
          - labels: 'job:dvc_messages_rejected:rate5m{job="disastervc-pods", service="replay", reason="bad_magic"}'
            value: 1
          - labels: 'job:dvc_messages_rejected:rate5m{job="disastervc-pods", service="actor", reason="bad_magic"}'
            value: 0
    alert_rule_test:
      - eval_time: 15m
        alertname: DisasterVCMessagesRejected
        exp_alerts:
          - exp_labels:
              severity: warning
              job: disastervc-pods
              service: replay
              reason: bad_magic
            exp_annotations:
              summary: "replay rejects 1 messages/s (reason bad_magic)"

  - name: a policy lag p90 above 8 versions for 10 minutes means the actors lag
    interval: 1m
    input_series:
      - series: 'dvc_learner_policy_lag_versions_bucket{job="disastervc-local", le="5"}'
        values: '0x30'
      - series: 'dvc_learner_policy_lag_versions_bucket{job="disastervc-local", le="8"}'
        values: '0x30'
      - series: 'dvc_learner_policy_lag_versions_bucket{job="disastervc-local", le="13"}'
        values: '0+10x30'
      - series: 'dvc_learner_policy_lag_versions_bucket{job="disastervc-local", le="+Inf"}'
        values: '0+10x30'
    promql_expr_test:
      - expr: job:dvc_learner_policy_lag_versions:p90_5m
        eval_time: 10m
        exp_samples:
          - labels: 'job:dvc_learner_policy_lag_versions:p90_5m{job="disastervc-local"}'
            value: 12.5
    alert_rule_test:
      - eval_time: 8m
        alertname: DisasterVCActorsLagging
        exp_alerts: []
      - eval_time: 25m
        alertname: DisasterVCActorsLagging
        exp_alerts:
          - exp_labels:
              severity: warning
              job: disastervc-local
            exp_annotations:
              summary: "DisasterVC policy lag p90 is 12.5 versions (job disastervc-local)"
              description: >-
                Actors act on stale weights: weight broadcasts are slow or lost, or the replay replays
                old batches. V-trace corrects for lag, but learning slows down as it grows.
