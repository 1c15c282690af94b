# AtlasVLA as a fleet on Kubernetes (>= 1.27 for native gRPC probes): several replicas behind a routing proxy.
#   kubectl apply -f deploy/k8s/atlasvla-fleet.yaml        (instead of atlasvla.yaml, the single-server setup)
#
# Episodes live in one server process, so every call of a robot must reach the replica that holds its episodes:
# - the replicas are a StatefulSet (atlasvla-replica-0, -1, -2: stable names, each its own DNS name through the
#   headless Service atlasvla-replicas, each reporting its name in response metadata x-atlasvla-replica);
# - the routing proxy (nginx, Deployment + Service atlasvla-router, the entry point of the robots) hashes each
#   call's x-robot-id metadata onto a consistent-hash ring of those names (deploy/nginx/atlasvla.conf), so a robot
#   always reaches the same replica, and losing a replica moves only that replica's robots;
# - robots set their robot id (atlasvla_client option robot_id, or start_episode(robot_id=...)).
# Scaling: change the StatefulSet's replicas AND the server lines of atlasvla-replicas.conf below, then restart
# the router (kubectl rollout restart deployment/atlasvla-router); about 1/N of the robots move to the new replica
# and start their next episode there. The namespace is "default" in the DNS names below: change it with yours.
#
# Every replica's readiness probe is grpc.health.v1: NOT_SERVING while the model loads and while draining after
# SIGTERM. The headless Service publishes not-ready pods too, so a draining replica keeps its robots (their live
# episodes finish during the drain delay; new episodes get UNAVAILABLE until the replica is back) instead of
# handing them to another replica mid-episode.
apiVersion: v1
kind: ConfigMap
metadata:
  name: atlasvla-fleet-config
  labels: {app.kubernetes.io/name: atlasvla, app.kubernetes.io/part-of: atlasvla-fleet}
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
  ATLASVLA_DRAIN_DELAY_S: "5"      # keep serving live episodes while the pod is being taken down
  ATLASVLA_DRAIN_GRACE_S: "20"     # then wait at most this for in-flight steps
  ATLASVLA_STATE_DIR: /var/lib/atlasvla/state   # episodes written on drain, resumed by the replica's next pod
  ATLASVLA_LOG_LEVEL: "INFO"
---
# Bearer tokens: one "token robot_id" per line (or a JSON object token -> robot id). A robot behind the router
# sets its client's robot_id to the robot id of its token. Replace the example before use:
#   kubectl create secret generic atlasvla-fleet-tokens --from-file=tokens.txt
apiVersion: v1
kind: Secret
metadata:
  name: atlasvla-fleet-tokens
  labels: {app.kubernetes.io/name: atlasvla, app.kubernetes.io/part-of: atlasvla-fleet}
type: Opaque
stringData:
  tokens.txt: |
    # token            robot id
    change-me-arm-1    arm-1
    change-me-arm-2    arm-2
---
# Headless: no virtual IP, one DNS name per pod (atlasvla-replica-0.atlasvla-replicas.<namespace>.svc...).
apiVersion: v1
kind: Service
metadata:
  name: atlasvla-replicas
  labels: {app.kubernetes.io/name: atlasvla, app.kubernetes.io/component: policy-server}
spec:
  clusterIP: None
  publishNotReadyAddresses: true
  selector: {app.kubernetes.io/name: atlasvla, app.kubernetes.io/component: policy-server}
  ports:
    - {name: grpc, port: 50051, targetPort: grpc, protocol: TCP, appProtocol: grpc}
    - {name: metrics, port: 9464, targetPort: metrics, protocol: TCP}
---
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: atlasvla-replica
  labels: {app.kubernetes.io/name: atlasvla, app.kubernetes.io/component: policy-server}
spec:
  serviceName: atlasvla-replicas
  replicas: 3                      # keep in step with atlasvla-replicas.conf in the router's ConfigMap
  podManagementPolicy: Parallel    # replicas are independent: start and replace them together
  updateStrategy:
    type: RollingUpdate
    rollingUpdate: {maxUnavailable: 1}
  selector:
    matchLabels: {app.kubernetes.io/name: atlasvla, app.kubernetes.io/component: policy-server}
  template:
    metadata:
      labels: {app.kubernetes.io/name: atlasvla, app.kubernetes.io/component: policy-server}
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "9464"
        prometheus.io/path: /metrics
    spec:
      # SIGTERM -> drain delay (5 s) + drain grace (20 s) + writing the episodes to the state dir; SIGKILL after.
      terminationGracePeriodSeconds: 40
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        fsGroup: 10001
      affinity:
        podAntiAffinity:           # spread the replicas over nodes: one lost node takes one replica's robots
          preferredDuringSchedulingIgnoredDuringExecution:
            - weight: 100
              podAffinityTerm:
                topologyKey: kubernetes.io/hostname
                labelSelector:
                  matchLabels: {app.kubernetes.io/name: atlasvla, app.kubernetes.io/component: policy-server}
      containers:
        - name: atlasvla
          image: atlasvla-server:latest
          imagePullPolicy: IfNotPresent
          args: []                        # e.g. ["--checkpoint", "/checkpoints/tiny-pick-place"]
          envFrom:
            - configMapRef: {name: atlasvla-fleet-config}
          env:
            - name: ATLASVLA_REPLICA_NAME  # the pod name, atlasvla-replica-<ordinal>: stable across restarts
              valueFrom:
                fieldRef: {fieldPath: metadata.name}
            - {name: HOME, value: /tmp}    # read-only root filesystem: caches go to the emptyDir
            - name: ATLASVLA_AUTH_TOKENS_FILE
              value: /etc/atlasvla/tokens/tokens.txt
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
            - {name: state, mountPath: /var/lib/atlasvla/state}
      volumes:
        - name: tokens
          secret: {secretName: atlasvla-fleet-tokens}
        - name: tmp
          emptyDir: {}
  volumeClaimTemplates:            # one volume per replica name: its episodes come back with it
    - metadata:
        name: state
        labels: {app.kubernetes.io/name: atlasvla, app.kubernetes.io/part-of: atlasvla-fleet}
      spec:
        accessModes: [ReadWriteOnce]
        resources:
          requests: {storage: 1Gi}
---
# A voluntary disruption (node drain, cluster upgrade) takes down one replica at a time: only its robots wait.
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: atlasvla-replica
  labels: {app.kubernetes.io/name: atlasvla, app.kubernetes.io/component: policy-server}
spec:
  maxUnavailable: 1
  selector:
    matchLabels: {app.kubernetes.io/name: atlasvla, app.kubernetes.io/component: policy-server}
---
# The routing proxy's configuration: atlasvla.conf and atlasvla-replicas.conf, the files of deploy/nginx/ (the
# tests check that these copies are identical to them).
apiVersion: v1
kind: ConfigMap
metadata:
  name: atlasvla-router-nginx
  labels: {app.kubernetes.io/name: atlasvla, app.kubernetes.io/component: router}
data:
  atlasvla.conf: |
    # AtlasVLA routing proxy: one gRPC entry point in front of several `atlasvla serve` replicas.
    #
    # A replica holds its episodes in memory, so every call of a robot must reach the replica that started the
    # robot's episode. The client sends metadata `x-robot-id` on every call (atlasvla_client option `robot_id`, else
    # the robot id given to start_episode); this proxy hashes it onto a ring of the replicas (`hash ... consistent`,
    # ketama): each robot sticks to one replica, and adding or losing a replica moves only that replica's share of
    # the robots. Every response names the replica that answered in metadata `x-atlasvla-replica`.
    #
    # Run:  nginx -p <writable prefix dir>/ -c <this file> -e stderr -g 'daemon off;'
    # Files next to this one: atlasvla-replicas.conf, one `server host:port ...;` line per replica (Kubernetes: the
    # StatefulSet pods' DNS names, see deploy/k8s/atlasvla-fleet.yaml). Temporary files and the pid file go under
    # the prefix (-p), so the configuration directory may be read-only. Works with nginx 1.22 (Debian bookworm, what
    # the tests run) and newer; from 1.25.1 nginx warns that `listen ... http2` is deprecated but still accepts it.
    #
    # Calls without `x-robot-id` (or with an empty one) are spread round robin over the replicas: an episode then
    # breaks on its next call unless it lands on the same replica by chance. Clients behind this proxy set a robot id.

    worker_processes 1;
    pid nginx.pid;
    error_log stderr warn;
    # A graceful stop (SIGQUIT, `nginx -s quit`) lets open streams finish, for at most this long.
    worker_shutdown_timeout 25s;

    events {
        worker_connections 4096;
    }

    http {
        # One JSON line per call: the routing key, the replica that answered and the gRPC outcome.
        log_format atlasvla escape=json
            '{"time":"$time_iso8601","client":"$remote_addr","method":"$uri",'
            '"robot_id":"$http_x_robot_id","replica":"$upstream_http_x_atlasvla_replica",'
            '"upstream":"$upstream_addr","http_status":"$status",'
            '"grpc_status":"$upstream_trailer_grpc_status","duration_s":"$request_time"}';
        access_log /dev/stdout atlasvla;

        client_body_temp_path client_body_temp;
        proxy_temp_path proxy_temp;
        fastcgi_temp_path fastcgi_temp;
        uwsgi_temp_path uwsgi_temp;
        scgi_temp_path scgi_temp;

        upstream atlasvla_replicas {
            hash $http_x_robot_id consistent;
            zone atlasvla_replicas 256k;
            include atlasvla-replicas.conf;
            # Idle connections kept open to the replicas (nginx opens one upstream connection per gRPC call).
            keepalive 64;
            keepalive_requests 100000;
            keepalive_timeout 300s;
        }

        server {
            listen 8080 http2;                 # cleartext HTTP/2 (h2c), what gRPC clients speak without TLS

            # Long-lived streams: a StreamSteps call stays open for a whole episode, idle between two control
            # steps. These bound the silence between two messages (not a call's length); the server's own
            # --episode-idle-timeout-s (300 s by default) ends abandoned episodes first.
            client_body_timeout 600s;          # between two request messages of a stream
            grpc_read_timeout 600s;            # between two response messages
            grpc_send_timeout 600s;
            send_timeout 600s;
            keepalive_timeout 900s;            # an idle client connection (a robot's channel between episodes)
            grpc_connect_timeout 2s;           # a replica that does not accept quickly counts as failed
            grpc_socket_keepalive on;          # TCP keepalive towards the replicas

            client_max_body_size 0;            # a stream's body is the whole episode; the server limits each message
            client_body_buffer_size 512k;      # one camera frame
            http2_max_concurrent_streams 256;

            location / {
                grpc_pass grpc://atlasvla_replicas;
                # A replica that refuses the connection is skipped: the call goes to the next replica on the ring
                # (where an old episode is unknown: NOT_FOUND, and a new one starts). Nothing is retried once the
                # request has been sent (gRPC calls are POSTs, which nginx never re-sends after that).
                grpc_next_upstream error timeout;
                grpc_next_upstream_tries 3;
                error_page 502 503 504 = @replica_unavailable;
            }

            # nginx's own failures (no replica reachable, a replica that timed out before answering) as the gRPC
            # status UNAVAILABLE, which clients retry with backoff, instead of an HTML error page.
            location @replica_unavailable {
                internal;
                default_type application/grpc;
                add_header grpc-status 14 always;
                add_header grpc-message "no AtlasVLA replica reachable for this robot; retry" always;
                return 200;
            }
        }
    }
  atlasvla-replicas.conf: |
    # The replicas behind the routing proxy, included into the `upstream` block of atlasvla.conf: one `server` line per
    # replica, in Kubernetes the stable DNS names of the StatefulSet's pods (deploy/k8s/atlasvla-fleet.yaml:
    # StatefulSet atlasvla-replica, headless Service atlasvla-replicas, namespace default; change `default` to your
    # namespace, and add a line per replica when you scale the StatefulSet).
    #
    # `resolve` re-resolves a name while nginx runs (a restarted pod keeps its name but gets a new address), through
    # the resolver below; it needs nginx 1.27.3 or newer. `max_fails=1 fail_timeout=10s`: a replica that refuses a
    # connection is left out of the ring for 10 s and its robots go to the next replica on the ring meanwhile.
    resolver kube-dns.kube-system.svc.cluster.local valid=5s ipv6=off;
    server atlasvla-replica-0.atlasvla-replicas.default.svc.cluster.local:50051 resolve max_fails=1 fail_timeout=10s;
    server atlasvla-replica-1.atlasvla-replicas.default.svc.cluster.local:50051 resolve max_fails=1 fail_timeout=10s;
    server atlasvla-replica-2.atlasvla-replicas.default.svc.cluster.local:50051 resolve max_fails=1 fail_timeout=10s;
---
# The routing proxy: stateless, so a Deployment; every router pod builds the same ring from the same names, so
# a robot reaches the same replica whichever router pod it connects through.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: atlasvla-router
  labels: {app.kubernetes.io/name: atlasvla, app.kubernetes.io/component: router}
spec:
  replicas: 2
  selector:
    matchLabels: {app.kubernetes.io/name: atlasvla, app.kubernetes.io/component: router}
  strategy:
    type: RollingUpdate
    rollingUpdate: {maxUnavailable: 0, maxSurge: 1}
  template:
    metadata:
      labels: {app.kubernetes.io/name: atlasvla, app.kubernetes.io/component: router}
    spec:
      # A pod reads the ConfigMap when it starts: kubectl rollout restart deployment/atlasvla-router after a change.
      # Stopping: preStop waits while the Service withdraws the pod, then the runtime sends the image's stop
      # signal (SIGQUIT for the official nginx image: a graceful stop, open streams get worker_shutdown_timeout).
      terminationGracePeriodSeconds: 40
      securityContext:
        runAsNonRoot: true
        runAsUser: 101                  # the nginx user of the official image
        runAsGroup: 101
      containers:
        - name: nginx
          image: nginx:1.28-alpine      # >= 1.27.3 for `resolve` in atlasvla-replicas.conf
          imagePullPolicy: IfNotPresent
          command: [nginx, -p, /tmp/, -c, /etc/atlasvla-router/atlasvla.conf, -e, stderr, -g, "daemon off;"]
          ports:
            - {name: grpc, containerPort: 8080, protocol: TCP}
          lifecycle:
            preStop:
              exec:
                command: [sleep, "5"]
          readinessProbe:
            tcpSocket: {port: grpc}
            periodSeconds: 5
          livenessProbe:
            tcpSocket: {port: grpc}
            periodSeconds: 20
            failureThreshold: 3
          resources:
            requests: {cpu: 250m, memory: 64Mi}
            limits: {cpu: "1", memory: 256Mi}
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities: {drop: [ALL]}
          volumeMounts:
            - {name: config, mountPath: /etc/atlasvla-router, readOnly: true}
            - {name: tmp, mountPath: /tmp}
      volumes:
        - name: config
          configMap: {name: atlasvla-router-nginx}
        - name: tmp
          emptyDir: {}
---
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: atlasvla-router
  labels: {app.kubernetes.io/name: atlasvla, app.kubernetes.io/component: router}
spec:
  minAvailable: 1
  selector:
    matchLabels: {app.kubernetes.io/name: atlasvla, app.kubernetes.io/component: router}
---
# The robots' entry point: atlasvla-router:50051.
apiVersion: v1
kind: Service
metadata:
  name: atlasvla-router
  labels: {app.kubernetes.io/name: atlasvla, app.kubernetes.io/component: router}
spec:
  selector: {app.kubernetes.io/name: atlasvla, app.kubernetes.io/component: router}
  ports:
    - {name: grpc, port: 50051, targetPort: grpc, protocol: TCP, appProtocol: grpc}
