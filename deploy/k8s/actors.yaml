# Actors: stateless, any number (`kubectl -n disastervc scale deployment/actors --replicas=N`). Each
# connects trajectories (PUSH) to the replay and weights (SUB) to the learner, as [cluster] in
# config.yaml says. A Deployment's pods have no ordinal, so the actor id (which seeds the envs and
# labels the metrics) is derived from the pod's name: distinct per pod, stable for its lifetime.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: actors
  namespace: disastervc
  labels:
    app.kubernetes.io/name: disastervc
    app.kubernetes.io/component: actor
spec:
  replicas: 2
  selector:
    matchLabels:
      app.kubernetes.io/name: disastervc
      app.kubernetes.io/component: actor
  strategy:
    type: RollingUpdate
    rollingUpdate:
      maxUnavailable: 1
      maxSurge: 1
  template:
    metadata:
      labels:
        app.kubernetes.io/name: disastervc
        app.kubernetes.io/component: actor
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
      # Spread actors over nodes when there are several ("across hosts"), but never refuse to run.
      topologySpreadConstraints:
        - maxSkew: 1
          topologyKey: kubernetes.io/hostname
          whenUnsatisfiable: ScheduleAnyway
          labelSelector:
            matchLabels:
              app.kubernetes.io/name: disastervc
              app.kubernetes.io/component: actor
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
        - name: actor
          image: disastervc:0.1.0
          imagePullPolicy: IfNotPresent
          env:
            - name: POD_NAME
              valueFrom:
                fieldRef:
                  fieldPath: metadata.name
          # `$$` is Kubernetes' escape for a literal `$` (it would expand `$(NAME)` itself); the shell
          # sees `$((0x$(...)))`: the first 7 hex digits of sha256(pod name), an integer < 2**28.
          command: ["/bin/sh", "-c"]
          args:
            - >-
              ACTOR_ID=$$((0x$$(printf '%s' "$POD_NAME" | sha256sum | cut -c1-7)))
              && exec dvc-actor --config=/etc/disastervc/config.toml --actor-id="$ACTOR_ID"
              --metrics-port=9100
          ports:
            - name: metrics
              containerPort: 9100
          # cpu: [cluster] actor_threads = 1 torch thread, plus the env stepping and ZeroMQ I/O threads
          resources:
            requests:
              cpu: "1"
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
            # only what this pod needs: the server's public key and the actor pair, never the server's secret
            items:
              - key: server.key
                path: server.key
              - key: actor.key
                path: actor.key
              - key: actor.key_secret
                path: actor.key_secret
        - name: curve-keys
          emptyDir:
            medium: Memory
            sizeLimit: 1Mi
        - name: tmp
          emptyDir:
            sizeLimit: 256Mi
