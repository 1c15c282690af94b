# AtlasVLA policy server. Build from the repository root, run with no arguments to serve the bundled checkpoint:
#   docker build -t atlasvla-server .
#   docker run --rm -p 50051:50051 -p 9464:9464 atlasvla-server
# Settings: `atlasvla serve` flags after the image name, or ATLASVLA_* environment variables (see
# `docker run --rm atlasvla-server --help`). Set the gRPC port with ATLASVLA_PORT (the health check reads it).
# Read-only root filesystem: docker run --read-only --tmpfs /tmp ... (the server writes nothing else).
#
# Build arguments:
#   BASE_IMAGE        a Python 3.11 image with `python` on PATH (default the official python:3.11-slim)
#   TORCH_INDEX_URL   where the pinned torch comes from: PyTorch's CPU wheel index by default; for GPU hosts a
#                     CUDA index, e.g. https://download.pytorch.org/whl/cu128 (run with --gpus all)
#   PIP_INDEX_URL     every other dependency (default PyPI)
ARG BASE_IMAGE=python:3.11-slim

FROM ${BASE_IMAGE} AS build
ENV PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PYTHONDONTWRITEBYTECODE=1
RUN python -m venv /opt/atlasvla
ENV PATH=/opt/atlasvla/bin:$PATH
WORKDIR /src
ARG TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu
ARG PIP_INDEX_URL=https://pypi.org/simple

# 1. torch, the version pinned in constraints.txt, from TORCH_INDEX_URL (without it pip would take the default
#    multi-GB CUDA build from PyPI); its dependencies from PIP_INDEX_URL. Headers, C++ test binaries and tools
#    are only for building extensions, so they are removed (torch_shm_manager stays).
COPY constraints.txt ./
RUN torch="$(grep '^torch==' constraints.txt)" \
    && pip install --no-deps --index-url "$TORCH_INDEX_URL" "$torch" \
    && pip install --index-url "$PIP_INDEX_URL" -c constraints.txt "$torch" \
    && site="$(python -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')" \
    && rm -rf "$site/torch/include" "$site/torch/test" "$site/torch/share/cmake" \
    && find "$site/torch/bin" -mindepth 1 -maxdepth 1 ! -name torch_shm_manager -exec rm -rf {} +

# 2. The dependencies the two projects declare (their pyproject.toml files, no extras), in a layer of their own:
#    a change to the sources reinstalls only the projects themselves, not grpcio, onnxruntime, opencv and the rest.
COPY client/pyproject.toml ./client/pyproject.toml
COPY pyproject.toml ./
RUN python -c "import tomllib; deps = [d for f in ('client/pyproject.toml', 'pyproject.toml') for d in tomllib.load(open(f, 'rb'))['project']['dependencies'] if not d.startswith('atlasvla')]; print(chr(10).join(deps))" > /tmp/requirements.txt \
    && pip install --index-url "$PIP_INDEX_URL" -c constraints.txt -r /tmp/requirements.txt \
    && rm /tmp/requirements.txt

# 3. The torch-free client (wire contract + generated stubs), then the ONNX Runtime exports of the bundled checkpoint
#    (int8 perception, which `docker run` serves, and float32 for --precision float32). The exports need only the
#    client and model/, imported from the source folder through a namespace path, so a change to the server, the
#    CLI, the training tools or the README reinstalls those (step 4) without exporting again.
COPY client/ ./client/
RUN pip install --index-url "$PIP_INDEX_URL" -c constraints.txt ./client
COPY model/ ./model/
RUN mkdir -p /tmp/ns/atlasvla && ln -s /src/model /tmp/ns/atlasvla/model \
    && for precision in int8 float32; do \
         out=/opt/atlasvla/onnx/bundled$([ "$precision" = int8 ] && echo -int8); \
         PYTHONPATH=/tmp/ns OMP_NUM_THREADS=1 python -m atlasvla.model.onnx_export --out "$out" --precision "$precision" \
         || exit 1; \
       done \
    && rm -rf /tmp/ns

# 4. The server, the CLI and the training tools. `.` without extras: the training tools' dependencies (the [train]
#    extra: h5py, tqdm, matplotlib) stay out of the image.
COPY pyproject.toml README.md ./
COPY server/ ./server/
COPY training/ ./training/
COPY cli/ ./cli/
RUN pip install --index-url "$PIP_INDEX_URL" -c constraints.txt . \
    && python -c "import atlasvla.cli, atlasvla.server.serve, atlasvla.model.policy, atlasvla_client" \
    && if python -c "import h5py" 2>/dev/null; then echo "training extra leaked into the image" >&2; exit 1; fi \
    && python -c "from atlasvla.model.onnx_export import read_manifest as r; from atlasvla.model.policy import AtlasPolicy as P; ids = {r(f'/opt/atlasvla/onnx/{d}')['checkpoint_id'] for d in ('bundled', 'bundled-int8')}; assert ids == {P.default().checkpoint_id}, ids" \
    && pip uninstall --yes --quiet pip

FROM ${BASE_IMAGE}
LABEL org.opencontainers.image.title="atlasvla-server" \
      org.opencontainers.image.description="AtlasVLA policy service (gRPC, Prometheus /metrics)" \
      org.opencontainers.image.licenses="Apache-2.0"
RUN groupadd --gid 10001 atlasvla \
    && useradd --uid 10001 --gid 10001 --no-create-home --home-dir /nonexistent --shell /usr/sbin/nologin atlasvla
COPY --from=build /opt/atlasvla /opt/atlasvla

ENV PATH=/opt/atlasvla/bin:$PATH \
    PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    HOME=/tmp \
    ATLASVLA_HOST=0.0.0.0 \
    ATLASVLA_PORT=50051 \
    ATLASVLA_METRICS_PORT=9464 \
    ATLASVLA_THREADS=1 \
    ATLASVLA_ONNX_DIR=/opt/atlasvla/onnx/bundled-int8 \
    ATLASVLA_PRECISION=int8 \
    ATLASVLA_DRAIN_DELAY_S=2 \
    ATLASVLA_DRAIN_GRACE_S=5 \
    ATLASVLA_LOG_LEVEL=INFO

USER 10001:10001
WORKDIR /tmp

# gRPC (PolicyService, grpc.health.v1, reflection) and Prometheus /metrics
EXPOSE 50051 9464

# SERVING only once the model is loaded; NOT_SERVING while draining after SIGTERM.
HEALTHCHECK --interval=10s --timeout=5s --start-period=60s --retries=3 \
    CMD ["python", "-m", "atlasvla.server.healthcheck"]

# SIGTERM drains: live episodes keep stepping for ATLASVLA_DRAIN_DELAY_S, in-flight calls get up to
# ATLASVLA_DRAIN_GRACE_S, then the server exits 0; 2 + 5 s fit `docker stop`'s default 10 s. Raising either,
# raise `docker stop -t` (Kubernetes: terminationGracePeriodSeconds) above their sum.
STOPSIGNAL SIGTERM
ENTRYPOINT ["atlasvla", "serve"]
CMD []
