# CURVE keys for the ZeroMQ sockets ([cluster] curve = "on" in config.yaml). Each pod projects only the
# keys its role needs (`items` of its curve-secret volume) and an init container copies them owner-only
# to /etc/disastervc/curve-keys ([cluster] keys_dir). Without them the services exit naming the
# missing file.
#
# This placeholder deliberately holds NO data: a placeholder value here would overwrite the real keys
# on every `kubectl apply -k`. Fill it once, before the workloads start (a Secret is flat, so the
# allow-list files of keys/authorized_clients/ become keys named authorized_clients.NAME.key):
#
#   kubectl apply -f deploy/k8s/namespace.yaml -f deploy/k8s/curve-keys-secret.yaml
#   dvc-cluster keys keys/
#   kubectl -n disastervc create secret generic curve-keys --from-file=keys/ \
#       --from-file=authorized_clients.actor.key=keys/authorized_clients/actor.key \
#       --from-file=authorized_clients.learner.key=keys/authorized_clients/learner.key \
#       --dry-run=client -o yaml | kubectl replace -f -
#   kubectl apply -k deploy/k8s
#
# `replace` drops kubectl's last-applied annotation, so later `kubectl apply -k deploy/k8s` runs leave
# the data alone. New keys later: the same `replace`, then `kubectl -n disastervc rollout restart` the
# StatefulSets and the Deployment (the init containers copy the keys at start). Keep keys/ out of git.
apiVersion: v1
kind: Secret
metadata:
  name: curve-keys
  namespace: disastervc
  labels:
    app.kubernetes.io/name: disastervc
type: Opaque
