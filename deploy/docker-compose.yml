# AtlasVLA policy server + Prometheus + Grafana on one host.
#   docker compose -f deploy/docker-compose.yml up --build
# gRPC on localhost:50051, metrics on localhost:9464/metrics, Prometheus on localhost:9090,
# Grafana on localhost:3000 (admin / admin; the "AtlasVLA policy service" dashboard is provisioned).
name: atlasvla

services:
  atlasvla:
    build:
      context: ..
      dockerfile: Dockerfile
    image: atlasvla-server:latest
    # Flags after the image's entrypoint (`atlasvla serve`); everything can also be set as ATLASVLA_* below.
    command: []
    environment:
      ATLASVLA_HOST: 0.0.0.0
      ATLASVLA_PORT: "50051"
      ATLASVLA_METRICS_PORT: "9464"
      ATLASVLA_MAX_EPISODES: "64"
      ATLASVLA_EPISODE_IDLE_TIMEOUT_S: "300"
      ATLASVLA_MAX_BATCH: "8"
      ATLASVLA_MAX_BATCH_WAIT_MS: "2"
      ATLASVLA_THREADS: "1"
      ATLASVLA_DRAIN_DELAY_S: "2"
      ATLASVLA_DRAIN_GRACE_S: "20"
      # ATLASVLA_CHECKPOINT: /checkpoints/my-run          # mount it below; default: bundled checkpoint / tiny
      # ATLASVLA_AUTH_TOKENS_FILE: /run/secrets/atlasvla_tokens
      # ATLASVLA_TLS_CERT: /run/secrets/tls_cert
      # ATLASVLA_TLS_KEY: /run/secrets/tls_key
    read_only: true                 # the server writes no file; /tmp is there for libraries
    tmpfs:
      - /tmp
    ports:
      - "50051:50051"
      - "9464:9464"
    # volumes:
    #   - ../runs/checkpoints:/checkpoints:ro
    stop_signal: SIGTERM
    stop_grace_period: 30s          # > drain delay + drain grace
    healthcheck:
      test: ["CMD", "python", "-m", "atlasvla.server.healthcheck"]
      interval: 10s
      timeout: 5s
      start_period: 60s
      retries: 3
    deploy:
      resources:
        limits:
          cpus: "2"
          memory: 4g
    restart: unless-stopped

  prometheus:
    image: prom/prometheus:v2.53.0
    command:
      - --config.file=/etc/prometheus/prometheus.yml
      - --storage.tsdb.retention.time=7d
    volumes:
      - ./prometheus/prometheus.yml:/etc/prometheus/prometheus.yml:ro
      - ./prometheus/alerts.yml:/etc/prometheus/alerts.yml:ro
    ports:
      - "9090:9090"
    depends_on:
      - atlasvla
    restart: unless-stopped

  grafana:
    image: grafana/grafana:11.1.0
    environment:
      GF_SECURITY_ADMIN_USER: admin
      GF_SECURITY_ADMIN_PASSWORD: admin
      GF_USERS_ALLOW_SIGN_UP: "false"
      GF_DASHBOARDS_DEFAULT_HOME_DASHBOARD_PATH: /var/lib/grafana/dashboards/atlasvla.json
    volumes:
      - ./grafana/provisioning:/etc/grafana/provisioning:ro
      - ./grafana/dashboards:/var/lib/grafana/dashboards:ro
    ports:
      - "3000:3000"
    depends_on:
      - prometheus
    restart: unless-stopped
