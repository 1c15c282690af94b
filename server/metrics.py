"""Prometheus metrics of the policy service, on their own registry (served at ``/metrics``)."""

from __future__ import annotations

import logging
from typing import Optional
from wsgiref.simple_server import WSGIServer

import grpc
from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, start_http_server

__all__ = ["ServiceMetrics"]

log = logging.getLogger("atlasvla.server.metrics")

# Seconds: 0.5 ms .. 10 min (a step of the tiny preset on a CPU takes tens of ms; of the paper preset on a GPU
# hundreds of ms, on a CPU tens of seconds to minutes).
_LATENCY_BUCKETS = (
    0.0005,
    0.001,
    0.002,
    0.003,
    0.005,
    0.0075,
    0.01,
    0.015,
    0.02,
    0.03,
    0.05,
    0.075,
    0.1,
    0.15,
    0.2,
    0.3,
    0.5,
    0.75,
    1.0,
    2.0,
    5.0,
    10.0,
    20.0,
    30.0,
    60.0,
    120.0,
    300.0,
    600.0,
)
_BATCH_BUCKETS = (1, 2, 3, 4, 6, 8, 12, 16, 24, 32, 64)


class ServiceMetrics:
    """All service metrics; one instance per server (each on a fresh registry, so tests can run many)."""

    def __init__(self, registry: Optional[CollectorRegistry] = None) -> None:
        self.registry = registry or CollectorRegistry(auto_describe=True)
        r = self.registry
        self.step_latency = Histogram(
            "atlasvla_step_latency_seconds",
            "Server-side step latency, request received to response ready (replays excluded)",
            buckets=_LATENCY_BUCKETS,
            registry=r,
        )
        self.step_queue = Histogram(
            "atlasvla_step_queue_seconds",
            "Time a step waited for a batch slot / the inference worker",
            buckets=_LATENCY_BUCKETS,
            registry=r,
        )
        self.step_model = Histogram(
            "atlasvla_step_model_seconds",
            "Batched forward pass (memory update + action sampling) that served the step",
            buckets=_LATENCY_BUCKETS,
            registry=r,
        )
        self.step_preprocess = Histogram(
            "atlasvla_step_preprocess_seconds",
            "Decoding and validation of the step request on the server",
            buckets=_LATENCY_BUCKETS,
            registry=r,
        )
        self.batch_size = Histogram(
            "atlasvla_batch_size", "Episodes stepped together per forward pass", buckets=_BATCH_BUCKETS, registry=r
        )
        self.steps = Counter("atlasvla_steps_total", "Steps served (replays excluded)", registry=r)
        self.replays = Counter("atlasvla_step_replays_total", "Retried step_index answered from the store", registry=r)
        self.episodes_started = Counter("atlasvla_episodes_started_total", "Episodes started", registry=r)
        self.episodes_ended = Counter("atlasvla_episodes_ended_total", "Episodes ended by EndEpisode", registry=r)
        self.episodes_expired = Counter(
            "atlasvla_episodes_expired_total", "Episodes reaped after the idle timeout", registry=r
        )
        self.episodes_resumed = Counter(
            "atlasvla_episodes_resumed_total", "Episodes resumed from --state-dir snapshots at start", registry=r
        )
        self.snapshots_written = Counter(
            "atlasvla_snapshots_written_total", "Episode snapshots written to --state-dir", registry=r
        )
        self.snapshot_failures = Counter(
            "atlasvla_snapshot_write_failures_total", "Episode snapshots that could not be written", registry=r
        )
        self.snapshots_rejected = Counter(
            "atlasvla_snapshots_rejected_total",
            "Snapshots refused at start (corrupt, truncated, other format version or checkpoint, over capacity)",
            registry=r,
        )
        self.snapshot_write = Histogram(
            "atlasvla_snapshot_write_seconds",
            "Time to write one episode snapshot (serialise, checksum, fsync, rename), on the snapshot thread",
            buckets=_LATENCY_BUCKETS,
            registry=r,
        )
        self.errors = Counter("atlasvla_errors_total", "Failed calls by gRPC status code", ["code"], registry=r)
        self.active_episodes = Gauge("atlasvla_active_episodes", "Episodes currently held", registry=r)
        self.world_occupancy = Gauge(
            "atlasvla_world_memory_occupancy",
            "Mean world-memory occupancy over active episodes (occupied slots / capacity, 0..1)",
            registry=r,
        )
        self.world_tokens = Gauge(
            "atlasvla_world_memory_tokens", "Occupied world-memory slots summed over active episodes", registry=r
        )
        self.serving = Gauge(
            "atlasvla_serving", "1 when the model is loaded and the server is not draining", registry=r
        )
        self.max_episodes = Gauge(
            "atlasvla_max_episodes", "Configured episode capacity (--max-episodes) of this server", registry=r
        )
        self.episode_limit = Gauge(
            "atlasvla_episode_limit",
            "Episodes this server holds at most: --max-episodes, lowered at start to what fits in memory",
            registry=r,
        )
        self.episode_state_bytes = Gauge(
            "atlasvla_episode_state_bytes",
            "Bytes of one episode's state (world memory, ego bank, instruction and camera tensors), measured at start",
            registry=r,
        )
        self.memory_budget_bytes = Gauge(
            "atlasvla_memory_budget_bytes",
            "Bytes the episodes' states may take in all (--memory-budget-bytes, else measured at start)",
            registry=r,
        )
        self.model_info = Gauge(
            "atlasvla_model_info",
            "1 for the served model: its checkpoint, preset, runtime (torch, onnx) and perception precision "
            "(float32, bfloat16, int8)",
            ["checkpoint_id", "preset", "runtime", "precision"],
            registry=r,
        )
        self._http: Optional[WSGIServer] = None

    def error(self, code: grpc.StatusCode) -> None:
        self.errors.labels(code=getattr(code, "name", str(code))).inc()

    def start_http(self, port: int, host: str) -> Optional[int]:
        """Serve ``/metrics`` on ``host:port`` (0 = a free port); returns the bound port, None if disabled."""
        if port < 0:
            return None
        httpd, _thread = start_http_server(port, addr=host, registry=self.registry)
        self._http = httpd
        bound = int(httpd.server_port)
        return bound

    def stop_http(self) -> None:
        if self._http is not None:
            try:
                self._http.shutdown()
                self._http.server_close()
            except Exception:  # pragma: no cover - shutdown of a closed socket
                log.warning("metrics server shutdown failed", exc_info=True)
            self._http = None
