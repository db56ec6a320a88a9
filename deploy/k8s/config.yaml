# The one config every DisasterVC pod reads (`--config /etc/disastervc/config.toml`), in the project's
# format: [train] TrainConfig, [algo] AlgoConfig overrides, [sim] SimParams, [cluster] ClusterConfig.
# The [cluster] endpoints are the *connect* addresses (stable StatefulSet DNS names); the pods that
# bind an endpoint override it with `tcp://*:PORT` on their command line, because ZeroMQ binds to an
# interface, not to a DNS name. Edit, then `kubectl apply -k deploy/k8s` and restart the pods
# (`kubectl -n disastervc rollout restart statefulset/replay statefulset/learner deployment/actors`).
apiVersion: v1
kind: ConfigMap
metadata:
  name: disastervc-config
  namespace: disastervc
  labels:
    app.kubernetes.io/name: disastervc
data:
  config.toml: |
    [train]
    algo = "drl-disastervc"
    scene = "city-earthquake"
    # The learner's checkpoints, TensorBoard scalars and logs: the PersistentVolume of learner-0.
    run_dir = "/runs"
    seed = 0
    device = "cpu"
    # Informational here (the actors Deployment's replicas is what runs); used by dvc-cluster up.
    actors = 2
    checkpoint_every_updates = 200
    # No coordinator runs in Kubernetes, so nothing stops the run at this count: the cluster
    # trains until you scale it down. It is the budget `dvc-cluster up --config` would use.
    total_env_steps = 1000000

    [algo]
    heads = 4
    b_K = 3
    b_M = 8

    [sim]
    snr0_db = 15.0

    [cluster]
    trajectories = "tcp://replay-0.replay.disastervc.svc.cluster.local:5555"
    batches = "tcp://replay-0.replay.disastervc.svc.cluster.local:5556"
    weights = "tcp://learner-0.learner.disastervc.svc.cluster.local:5557"
    # /metrics must answer on the pod IP: the kubelet's probes and Prometheus come from outside.
    metrics_host = "0.0.0.0"
    # CURVE on every socket (traffic crosses the pod network). The init container of each pod copies
    # its part of the curve-keys Secret here (see curve-keys-secret.yaml).
    curve = "on"
    keys_dir = "/etc/disastervc/curve-keys"
    republish_interval_s = 2.0
    # Actors may start long before the learner publishes (image pulls, checkpoint loading);
    # one that still gives up exits 3 and Kubernetes restarts it.
    weights_wait_s = 600.0
    actor_threads = 1
    # The learner pod's CPU limit; 0 would count the node's cores, not the pod's.
    learner_threads = 4

    [cluster.sockets]
    send_hwm = 4
    recv_hwm = 4
    heartbeat_interval_s = 1.0
    heartbeat_liveness = 5
    reconnect_ivl_ms = 100
    reconnect_ivl_max_ms = 5000
