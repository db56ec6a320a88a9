# The learner: one pod with a stable DNS name, learner-0.learner.disastervc.svc.cluster.local, that
# binds weights (PUB, actors subscribe) and asks the replay for batches. Its run directory /runs
# (checkpoints/, tb/) is a PersistentVolume, and it always starts with --resume: a rescheduled or
# restarted pod continues from its newest checkpoint (update count and weight version go on).
apiVersion: v1
kind: Service
metadata:
  name: learner
  namespace: disastervc
  labels:
    app.kubernetes.io/name: disastervc
    app.kubernetes.io/component: learner
spec:
  clusterIP: None
  publishNotReadyAddresses: true
  selector:
    app.kubernetes.io/name: disastervc
    app.kubernetes.io/component: learner
  ports:
    - name: weights
      port: 5557
      targetPort: weights
    - name: metrics
      port: 9100
      targetPort: metrics
---
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: learner
  namespace: disastervc
  labels:
    app.kubernetes.io/name: disastervc
    app.kubernetes.io/component: learner
spec:
  serviceName: learner
  replicas: 1  # one learner owns the weights; a second would publish a competing version line
  selector:
    matchLabels:
      app.kubernetes.io/name: disastervc
      app.kubernetes.io/component: learner
  template:
    metadata:
      labels:
        app.kubernetes.io/name: disastervc
        app.kubernetes.io/component: learner
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "9100"
        prometheus.io/path: /metrics
    spec:
      automountServiceAccountToken: false
      # SIGTERM makes the learner write a final checkpoint; give it time before SIGKILL.
      terminationGracePeriodSeconds: 90
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001  # the volume's files become writable by the non-root user
        seccompProfile:
          type: RuntimeDefault
      # The CURVE loader refuses secret files that group or others can read, and a Secret volume's files
      # are root-owned with fsGroup's group bits added; so copy them, owner-only (0400) and owned by this user,
      # into a memory-backed emptyDir the service reads ([cluster] keys_dir).
      initContainers:
        - name: curve-keys
          image: disastervc:0.1.0
          imagePullPolicy: IfNotPresent
          command: ["/bin/sh", "-c"]
          args:
            - >-
              umask 077 && cp -RL /etc/disastervc/curve-secret/. /etc/disastervc/curve-keys/
              && rm -rf /etc/disastervc/curve-keys/..?*
          resources:
            requests:
              cpu: 10m
              memory: 16Mi
            limits:
              cpu: 100m
              memory: 64Mi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: curve-secret
              mountPath: /etc/disastervc/curve-secret
              readOnly: true
            - name: curve-keys
              mountPath: /etc/disastervc/curve-keys
      containers:
        - name: learner
          image: disastervc:0.1.0
          imagePullPolicy: IfNotPresent
          command: ["dvc-learner"]
          args:
            - --config=/etc/disastervc/config.toml
            - --weights=tcp://*:5557
            - --run-dir=/runs
            - --resume
            - --metrics-port=9100
          ports:
            - name: weights
              containerPort: 5557
            - name: metrics
              containerPort: 9100
          # cpu limit = [cluster] learner_threads in config.yaml. For a GPU node: a CUDA build of the
          # image, `--device=cuda` here and `nvidia.com/gpu: 1` under limits (see deploy/README.md).
          resources:
            requests:
              cpu: "4"
              memory: 4Gi
            limits:
              cpu: "4"
              memory: 8Gi
          livenessProbe:
            httpGet:
              path: /metrics
              port: metrics
            initialDelaySeconds: 30
            periodSeconds: 20
            timeoutSeconds: 5
            failureThreshold: 3
          readinessProbe:
            httpGet:
              path: /metrics
              port: metrics
            periodSeconds: 10
            timeoutSeconds: 5
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: runs
              mountPath: /runs
            - name: config
              mountPath: /etc/disastervc/config.toml
              subPath: config.toml
              readOnly: true
            - name: curve-keys
              mountPath: /etc/disastervc/curve-keys
              readOnly: true
            - name: tmp
              mountPath: /tmp
      volumes:
        - name: config
          configMap:
            name: disastervc-config
        - name: curve-secret
          secret:
            secretName: curve-keys
            defaultMode: 0400
            # optional: the pod starts without keys and the service says which file is missing
            optional: true
            # only what this pod needs: the server pair (it binds weights), its client pair (it connects to the replay), the allow-list
            items:
              - key: server.key
                path: server.key
              - key: server.key_secret
                path: server.key_secret
              - key: learner.key
                path: learner.key
              - key: learner.key_secret
                path: learner.key_secret
              - key: authorized_clients.actor.key
                path: authorized_clients/actor.key
        - name: curve-keys
          emptyDir:
            medium: Memory
            sizeLimit: 1Mi
        - name: tmp
          emptyDir:
            sizeLimit: 1Gi
  volumeClaimTemplates:
    - metadata:
        name: runs
        labels:
          app.kubernetes.io/name: disastervc
          app.kubernetes.io/component: learner
      spec:
        accessModes: ["ReadWriteOnce"]
        # storageClassName: unset = the cluster's default StorageClass
        resources:
          requests:
            storage: 20Gi
