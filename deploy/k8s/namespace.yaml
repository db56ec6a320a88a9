# Everything DisasterVC runs lives in this namespace; the DNS names in config.yaml's [cluster] table
# (replay-0.replay.disastervc.svc.cluster.local, ...) depend on it.
apiVersion: v1
kind: Namespace
metadata:
  name: disastervc
  labels:
    app.kubernetes.io/name: disastervc
