# AtlasVLA policy server (CPU). Build from the repository root:
#   docker build -t atlasvla:latest .
#   docker run --rm -p 50051:50051 -p 9464:9464 atlasvla:latest --preset tiny
# Settings come from flags after the image name or ATLASVLA_* environment variables (see `atlasvla serve --help`).
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

WORKDIR /app

# 1. CPU-only torch, pinned by the repository's constraints (an unpinned torch pulls a multi-GB CUDA build).
#    Pass PyTorch's CPU wheel index as TORCH_INDEX_URL to get the small CPU build; without it pip takes the
#    default build of the pinned version from your configured index.
ARG TORCH_INDEX_URL=""
COPY constraints.txt ./
RUN if [ -n "$TORCH_INDEX_URL" ]; then \
        pip install --index-url "$TORCH_INDEX_URL" "torch==$(grep '^torch==' constraints.txt | cut -d= -f3)"; \
    else pip install -c constraints.txt torch; fi

# 2. The torch-free client (wire contract + generated stubs), then the server/model distribution.
COPY client/ ./client/
COPY pyproject.toml README.md* ./
COPY proto/ ./proto/
COPY model/ ./model/
COPY server/ ./server/
COPY training/ ./training/
COPY cli/ ./cli/
# `.` is the server: no [train] extra (h5py, tqdm, matplotlib stay out of the image)
RUN pip install -c constraints.txt ./client . \
    && python -c "import atlasvla.cli, atlasvla.server.serve, atlasvla.model.policy, atlasvla_client" \
    && useradd --system --uid 10001 --home-dir /app --shell /usr/sbin/nologin atlasvla

USER 10001

ENV ATLASVLA_HOST=0.0.0.0 \
    ATLASVLA_PORT=50051 \
    ATLASVLA_METRICS_PORT=9464 \
    ATLASVLA_THREADS=1 \
    ATLASVLA_DRAIN_DELAY_S=2 \
    ATLASVLA_LOG_LEVEL=INFO

# gRPC (PolicyService, grpc.health.v1, reflection) and Prometheus /metrics
EXPOSE 50051 9464

# SERVING only once the model is loaded; NOT_SERVING while draining after SIGTERM.
HEALTHCHECK --interval=10s --timeout=5s --start-period=60s --retries=3 \
    CMD ["python", "-m", "atlasvla.server.healthcheck"]

STOPSIGNAL SIGTERM
ENTRYPOINT ["atlasvla", "serve"]
# No arguments: serve the bundled checkpoint if present, else an untrained `tiny` (AtlasPolicy.default()).
CMD []
