# The replay (RER): one pod with a stable DNS name, replay-0.replay.disastervc.svc.cluster.local.
# It binds trajectories (PULL, actors push) and batches (ROUTER, the learner asks). Its buffer lives
# in memory only: a restarted replay starts empty and refills from the actors within seconds.
apiVersion: v1
kind: Service
metadata:
  name: replay
  namespace: disastervc
  labels:
    app.kubernetes.io/name: disastervc
    app.kubernetes.io/component: replay
spec:
  clusterIP: None  # headless: DNS names the pod itself, ZeroMQ connects straight to it
  # Publish the pod's address before it is ready: ZeroMQ peers reconnect on their own, and waiting
  # for readiness would only delay the first connection.
  publishNotReadyAddresses: true
  selector:
    app.kubernetes.io/name: disastervc
    app.kubernetes.io/component: replay
  ports:
    - name: trajectories
      port: 5555
      targetPort: trajectories
    - name: batches
      port: 5556
      targetPort: batches
    - name: metrics
      port: 9100
      targetPort: metrics
---
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: replay
  namespace: disastervc
  labels:
    app.kubernetes.io/name: disastervc
    app.kubernetes.io/component: replay
spec:
  serviceName: replay
  replicas: 1  # one RER: the learner talks to exactly one replay
  selector:
    matchLabels:
      app.kubernetes.io/name: disastervc
      app.kubernetes.io/component: replay
  template:
    metadata:
      labels:
        app.kubernetes.io/name: disastervc
        app.kubernetes.io/component: replay
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "9100"
        prometheus.io/path: /metrics
    spec:
      automountServiceAccountToken: false
      terminationGracePeriodSeconds: 30
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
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
        - name: replay
          image: disastervc:0.1.0
          imagePullPolicy: IfNotPresent
          command: ["dvc-replay"]
          args:
            - --config=/etc/disastervc/config.toml
            - --trajectories=tcp://*:5555
            - --batches=tcp://*:5556
            - --metrics-port=9100
          ports:
            - name: trajectories
              containerPort: 5555
            - name: batches
              containerPort: 5556
            - name: metrics
              containerPort: 9100
          # b_M = 8 trajectory batches of ~32 MB on city-earthquake, plus the receive queues
          resources:
            requests:
              cpu: 500m
              memory: 1Gi
            limits:
              cpu: "2"
              memory: 2Gi
          livenessProbe:
            httpGet:
              path: /metrics
              port: metrics
            initialDelaySeconds: 15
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
            # only what this pod needs: the server pair and the allow-list of client keys it accepts (actors, learner)
            items:
              - key: server.key
                path: server.key
              - key: server.key_secret
                path: server.key_secret
              - key: authorized_clients.actor.key
                path: authorized_clients/actor.key
              - key: authorized_clients.learner.key
                path: authorized_clients/learner.key
        - name: curve-keys
          emptyDir:
            medium: Memory
            sizeLimit: 1Mi
        - name: tmp
          emptyDir:
            sizeLimit: 256Mi
