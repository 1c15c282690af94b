# AtlasVLA policy service on Kubernetes (>= 1.27 for native gRPC probes).
#   kubectl apply -f deploy/k8s/atlasvla.yaml
#
# One server. Episodes live in one server process (world memory + ego bank per episode), so a robot must keep
# talking to the replica that started its episode: for more than one replica use atlasvla-fleet.yaml (a
# StatefulSet behind a routing proxy that hashes each robot's x-robot-id onto one replica) instead of this file.
# The readiness probe is the standard grpc.health.v1 service: NOT_SERVING while the model loads and while
# draining after SIGTERM, so endpoints are removed before the pod stops accepting calls.
apiVersion: v1
kind: ConfigMap
metadata:
  name: atlasvla-config
  labels: {app.kubernetes.io/name: atlasvla}
data:
  ATLASVLA_HOST: "0.0.0.0"
  ATLASVLA_PORT: "50051"
  ATLASVLA_METRICS_PORT: "9464"
  ATLASVLA_MAX_EPISODES: "64"
  ATLASVLA_EPISODE_IDLE_TIMEOUT_S: "300"
  ATLASVLA_MAX_BATCH: "8"
  ATLASVLA_MAX_BATCH_WAIT_MS: "2"
  ATLASVLA_THREADS: "1"
  ATLASVLA_MAX_MESSAGE_BYTES: "8388608"
  ATLASVLA_DRAIN_DELAY_S: "5"      # keep serving live episodes while endpoints are withdrawn
  ATLASVLA_DRAIN_GRACE_S: "20"     # then wait at most this for in-flight steps
  ATLASVLA_LOG_LEVEL: "INFO"
---
# Bearer tokens: one "token robot_id" per line (or a JSON object token -> robot id).
# Replace the example before use:  kubectl create secret generic atlasvla-tokens --from-file=tokens.txt
apiVersion: v1
kind: Secret
metadata:
  name: atlasvla-tokens
  labels: {app.kubernetes.io/name: atlasvla}
type: Opaque
stringData:
  tokens.txt: |
    # token            robot id
    change-me-arm-1    arm-1
    change-me-arm-2    arm-2
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: atlasvla
  labels: {app.kubernetes.io/name: atlasvla, app.kubernetes.io/component: policy-server}
spec:
  replicas: 1
  selector:
    matchLabels: {app.kubernetes.io/name: atlasvla}
  strategy:
    type: RollingUpdate
    rollingUpdate: {maxUnavailable: 0, maxSurge: 1}
  template:
    metadata:
      labels: {app.kubernetes.io/name: atlasvla, app.kubernetes.io/component: policy-server}
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "9464"
        prometheus.io/path: /metrics
    spec:
      terminationGracePeriodSeconds: 40   # > drain delay (5) + drain grace (20) + margin
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        fsGroup: 10001
      containers:
        - name: atlasvla
          image: atlasvla-server:latest
          imagePullPolicy: IfNotPresent
          args: []                        # e.g. ["--checkpoint", "/checkpoints/tiny-pick-place"]
          envFrom:
            - configMapRef: {name: atlasvla-config}
          env:
            - {name: HOME, value: /tmp}    # read-only root filesystem: caches go to the emptyDir
            - name: ATLASVLA_AUTH_TOKENS_FILE
              value: /etc/atlasvla/tokens/tokens.txt
            # TLS (and mTLS with a client CA): mount a kubernetes.io/tls secret and set
            # - {name: ATLASVLA_TLS_CERT, value: /etc/atlasvla/tls/tls.crt}
            # - {name: ATLASVLA_TLS_KEY, value: /etc/atlasvla/tls/tls.key}
            # - {name: ATLASVLA_TLS_CLIENT_CA, value: /etc/atlasvla/tls/ca.crt}
            # The native grpc probes below speak plaintext; with TLS use exec probes instead:
            #   exec: {command: [python, -m, atlasvla.server.healthcheck, --tls-ca, /etc/atlasvla/tls/ca.crt,
            #                    --server-name, atlasvla]}
          ports:
            - {name: grpc, containerPort: 50051, protocol: TCP}
            - {name: metrics, containerPort: 9464, protocol: TCP}
          startupProbe:                   # model loading: up to 5 minutes
            grpc: {port: 50051}
            periodSeconds: 5
            failureThreshold: 60
          readinessProbe:
            grpc: {port: 50051}
            periodSeconds: 5
            timeoutSeconds: 3
            failureThreshold: 1
          livenessProbe:
            grpc: {port: 50051, service: atlasvla.v1.PolicyService}
            periodSeconds: 20
            timeoutSeconds: 5
            failureThreshold: 3
          resources:
            requests: {cpu: "2", memory: 2Gi}
            limits: {cpu: "2", memory: 4Gi}
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities: {drop: [ALL]}
          volumeMounts:
            - {name: tokens, mountPath: /etc/atlasvla/tokens, readOnly: true}
            - {name: tmp, mountPath: /tmp}
      volumes:
        - name: tokens
          secret: {secretName: atlasvla-tokens}
        - name: tmp
          emptyDir: {}
---
apiVersion: v1
kind: Service
metadata:
  name: atlasvla
  labels: {app.kubernetes.io/name: atlasvla}
spec:
  selector: {app.kubernetes.io/name: atlasvla}
  sessionAffinity: ClientIP              # keep a robot on the replica holding its episodes
  ports:
    - {name: grpc, port: 50051, targetPort: grpc, protocol: TCP, appProtocol: grpc}
    - {name: metrics, port: 9464, targetPort: metrics, protocol: TCP}
