# fapc-server replicas. A StatefulSet gives each replica a stable DNS name
# (fapc-0.fapc-headless, ...), which the nginx upstream below lists; sessions are
# pinned to a replica by the proxy's consistent hash of x-fapc-session.
apiVersion: v1
kind: Service
metadata:
  name: fapc-headless
  labels: { app: fapc-server }
spec:
  clusterIP: None
  selector: { app: fapc-server }
  ports:
    - { name: grpc, port: 50051, targetPort: grpc }
    - { name: metrics, port: 9464, targetPort: metrics }
---
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: fapc
spec:
  serviceName: fapc-headless
  replicas: 3
  podManagementPolicy: Parallel
  selector:
    matchLabels: { app: fapc-server }
  template:
    metadata:
      labels: { app: fapc-server }
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "9464"
    spec:
      # SIGTERM starts the drain (health NOT_SERVING, no new sessions, in-flight frames
      # finish within grace_s); the pod gets that long plus a margin.
      terminationGracePeriodSeconds: 40
      securityContext: { runAsNonRoot: true, runAsUser: 10001 }
      containers:
        - name: fapc-server
          image: fapc-server:cpu
          args: ["--log-format", "json"]
          env:
            - { name: FAPC_GRACE_S, value: "30" }
            - { name: FAPC_LIMITS_MAX_SESSIONS, value: "16" }
            - { name: FAPC_WORKERS_WORKERS, value: "2" }
            # the shared snapshot store (redis.yaml): drained sessions resume on any replica
            - { name: FAPC_SNAPSHOTS_STORE, value: redis }
            - { name: FAPC_SNAPSHOTS_REDIS_URL, value: "redis://fapc-redis:6379/0" }
            - { name: FAPC_SNAPSHOTS_TTL_S, value: "86400" }
            # a session's snapshot must fit Redis's largest value (proto-max-bulk-len,
            # 512 MB): about 1.8 million points at ~291 B each; the server warns otherwise
            - { name: FAPC_LIMITS_MAX_POINTS_PER_SESSION, value: "1500000" }
          ports:
            - { name: grpc, containerPort: 50051 }
            - { name: metrics, containerPort: 9464 }
          readinessProbe:
            grpc: { port: 50051 }
            periodSeconds: 5
            failureThreshold: 1
          livenessProbe:
            grpc: { port: 50051 }
            initialDelaySeconds: 30
            periodSeconds: 10
            failureThreshold: 6
          lifecycle:
            preStop:
              # let the endpoints controller and the proxy see NOT_SERVING before SIGTERM
              exec: { command: ["sleep", "5"] }
          resources:
            requests: { cpu: "2", memory: 2Gi }
            limits: { cpu: "2", memory: 4Gi }
---
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: fapc
spec:
  maxUnavailable: 1
  selector:
    matchLabels: { app: fapc-server }
