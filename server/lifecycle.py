"""The whole service on one asyncio loop: bind, load the policy, health, reaper, drain and stop.

``PolicyServer`` wires the pieces together:

- ``PolicyServicer`` (``servicer``) answers the six RPCs of ``atlasvla.v1.PolicyService``;
- ``AuthInterceptor`` (``auth``) rejects calls without a known bearer token when a tokens file is set;
- ``grpc.health.v1`` reports NOT_SERVING while the model loads and while draining; reflection is on;
- ``Batcher`` loads the policy (``policy_loading.load_policy``) and owns it on its worker threads; once it is
  loaded, ``capacity.measure_capacity`` sizes one episode's state against the memory budget and the
  ``EpisodeStore`` holds at most the episodes that fit; the reaper drops idle ones;
- ``drain()`` (SIGTERM in ``atlasvla serve``): stop accepting episodes, finish in-flight steps (waiting up to
  ``--drain-grace-s``, stretched to ``DRAIN_STEP_FACTOR`` x the longest step seen), write every live episode's
  snapshot to ``--state-dir`` (when set), stop;
- with ``--state-dir``, a starting server resumes the episodes snapshotted there before it reports SERVING
  (``snapshots``).
"""

from __future__ import annotations

import asyncio
import logging
import os
import time
from pathlib import Path
from typing import Callable, Optional

import grpc
from grpc_health.v1 import health, health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection

from atlasvla.model.policy import AtlasPolicy
from atlasvla_client._proto import policy_pb2_grpc

from .auth import AuthInterceptor
from .batcher import Batcher
from .capacity import CapacityError, EpisodeCapacity, measure_capacity
from .episode_store import EpisodeStore
from .metrics import ServiceMetrics
from .policy_loading import PolicyLoadError, auto_workers, load_policy
from .replica import ReplicaInterceptor
from .resume import resume_episodes, snapshot_store, write_snapshots
from .servicer import SERVICE_NAME, PolicyServicer, ServedModel
from .settings import ServerSettings, load_auth_tokens
from .warmup import warm_up

__all__ = ["DRAIN_STEP_FACTOR", "PolicyServer", "drain_wait_s"]

log = logging.getLogger("atlasvla.server")

#: The drain waits for in-flight calls up to this many times the longest forward pass seen (a step in flight has
#: at most one to go, and one batch of the steps queued behind it may still run), when that is longer than the grace.
DRAIN_STEP_FACTOR = 3.0


def drain_wait_s(grace_s: float, longest_step_s: float) -> float:
    """How long a drain waits for in-flight calls: ``grace_s`` (``--drain-grace-s``), stretched to
    ``DRAIN_STEP_FACTOR`` times the longest forward pass seen so a step in flight is answered even when a step
    takes longer than the grace (the paper preset on a CPU: tens of seconds to minutes)."""
    return max(float(grace_s), DRAIN_STEP_FACTOR * float(longest_step_s))


def _server_credentials(settings: ServerSettings) -> grpc.ServerCredentials:
    """TLS credentials from the PEM files of the settings; client certificates required when a CA is set."""
    if settings.tls_cert is None or settings.tls_key is None:
        raise ValueError("TLS needs both --tls-cert and --tls-key")
    key = Path(settings.tls_key).read_bytes()
    cert = Path(settings.tls_cert).read_bytes()
    ca = Path(settings.tls_client_ca).read_bytes() if settings.tls_client_ca else None
    return grpc.ssl_server_credentials([(key, cert)], root_certificates=ca, require_client_auth=ca is not None)


def _check_state_dir(directory: Path) -> None:
    """Create ``--state-dir`` if needed; OSError when it cannot be written."""
    directory.mkdir(parents=True, exist_ok=True)
    if not os.access(directory, os.W_OK | os.X_OK):
        raise PermissionError(f"--state-dir {directory} is not writable")


class PolicyServer:
    """The whole service on the running asyncio loop.

    ``await start()`` binds the ports (``port`` / ``metrics_port`` hold the bound values, useful with 0) and
    loads the policy on the inference worker in the background (health NOT_SERVING until it is ready);
    ``await wait_ready()`` waits for the policy; ``await drain()`` shuts down gracefully.

    The policy comes from ``policy`` (already built), else ``loader()`` (called on the inference worker),
    else :func:`load_policy` of the settings.
    """

    def __init__(
        self,
        settings: ServerSettings,
        *,
        policy: Optional[AtlasPolicy] = None,
        loader: Optional[Callable[[], AtlasPolicy]] = None,
    ) -> None:
        self.settings = settings
        self.metrics = ServiceMetrics()
        self.metrics.max_episodes.set(settings.max_episodes)
        if policy is not None:
            built = policy
            self._loader: Callable[[], AtlasPolicy] = lambda: built
        elif loader is not None:
            self._loader = loader
        else:
            self._loader = lambda: load_policy(settings)
        if settings.warm_up:
            load = self._loader

            def load_and_warm_up() -> AtlasPolicy:
                policy = load()
                self.batcher.record_batch(warm_up(policy, settings.max_batch))  # the drain's first step time
                return policy

            self._loader = load_and_warm_up
        self.tokens = load_auth_tokens(settings.auth_tokens_file) if settings.auth_tokens_file else None
        self.store = EpisodeStore(
            settings.max_episodes,
            settings.episode_idle_timeout_s,
            remember_expired=settings.expired_ids_remembered,
            on_change=self._update_gauges,
        )
        self.batcher = Batcher(
            self._loader,
            max_batch=settings.max_batch,
            max_wait_ms=settings.max_batch_wait_ms,
            threads=settings.threads,
            workers=settings.inference_workers or auto_workers(settings.threads),
            on_batch=lambda n, s: self.metrics.batch_size.observe(n),
        )
        self.servicer = PolicyServicer(settings, self.batcher, self.store, self.metrics, self.tokens)
        self.health = health.aio.HealthServicer()
        self.server: Optional[grpc.aio.Server] = None
        self.port: Optional[int] = None
        self.metrics_port: Optional[int] = None
        self._tasks: list[asyncio.Task[None]] = []
        self._ready = asyncio.Event()
        self._stopped = asyncio.Event()
        self._skip_delay = asyncio.Event()
        self.load_error: Optional[BaseException] = None

    @property
    def address(self) -> str:
        return f"{self.settings.host}:{self.port}"

    def _update_gauges(self, store: EpisodeStore) -> None:
        ratio, tokens = store.world_stats()
        self.metrics.active_episodes.set(len(store))
        self.metrics.world_occupancy.set(ratio)
        self.metrics.world_tokens.set(tokens)

    async def _set_health(self, status: int) -> None:
        await self.health.set("", status)
        await self.health.set(SERVICE_NAME, status)

    async def start(self) -> None:
        """Bind the gRPC and metrics ports, start serving (NOT_SERVING) and load the policy in the background."""
        s = self.settings
        transport_limit = s.max_message_bytes + max(1024 * 1024, s.max_message_bytes // 4)
        options = [
            ("grpc.max_receive_message_length", transport_limit),
            ("grpc.max_send_message_length", 64 * 1024 * 1024),
            ("grpc.so_reuseport", 0),
            ("grpc.keepalive_permit_without_calls", 1),
            ("grpc.http2.min_ping_interval_without_data_ms", 5000),
        ]
        # The replica interceptor comes first so that it also wraps the auth interceptor's denials.
        interceptors: list[grpc.aio.ServerInterceptor] = [ReplicaInterceptor(s.replica_name)]
        if self.tokens is not None:
            interceptors.append(AuthInterceptor(self.tokens, self.metrics, SERVICE_NAME))
        server = grpc.aio.server(options=options, interceptors=interceptors)
        self.server = server
        policy_pb2_grpc.add_PolicyServiceServicer_to_server(self.servicer, server)
        health_pb2_grpc.add_HealthServicer_to_server(self.health, server)
        reflection.enable_server_reflection((SERVICE_NAME, health.SERVICE_NAME, reflection.SERVICE_NAME), server)
        await self._set_health(health_pb2.HealthCheckResponse.NOT_SERVING)
        addr = f"{s.host}:{s.port}"
        if s.tls:
            self.port = server.add_secure_port(addr, _server_credentials(s))
        else:
            self.port = server.add_insecure_port(addr)
        if not self.port:
            raise RuntimeError(f"could not bind {addr}")
        if s.state_dir:
            _check_state_dir(Path(s.state_dir))
        self.metrics_port = self.metrics.start_http(s.metrics_port, s.metrics_host or s.host)
        await server.start()
        self.batcher.start()
        self._tasks.append(asyncio.ensure_future(self._load()))
        self._tasks.append(asyncio.ensure_future(self._reaper()))
        log.info(
            "replica %s listening on %s (%s%s%s); metrics %s; max_batch=%d max_wait=%.1fms max_episodes=%d "
            "idle_timeout=%gs",
            s.replica_name,
            self.address,
            "TLS" if s.tls else "plaintext",
            "+mTLS" if s.tls_client_ca else "",
            ", token auth" if self.tokens else "",
            f"http://{s.metrics_host or s.host}:{self.metrics_port}/metrics" if self.metrics_port else "off",
            s.max_batch,
            s.max_batch_wait_ms,
            s.max_episodes,
            s.episode_idle_timeout_s,
        )

    async def _load(self) -> None:
        """Wait for the worker to load the policy, hand it to the servicer and report SERVING."""
        t0 = time.perf_counter()
        try:
            policy = await self.batcher.wait_loaded()
            capacity = await self._limit_episodes()
            model = ServedModel.describe(policy, self.settings, max_episodes=capacity.limit)
        except BaseException as exc:
            self.load_error = exc
            if isinstance(exc, (PolicyLoadError, CapacityError)):  # the message says what to fix
                log.error("could not load the policy: %s", exc)
            else:
                log.error("could not load the policy: %r", exc, exc_info=exc)
            self._ready.set()
            return
        if self.settings.state_dir:
            snaps = snapshot_store(self.settings.state_dir, model.info.checkpoint_id, self.store, self.metrics)
            await resume_episodes(snaps, self.store, self.batcher, self.metrics, model)
            self.servicer.snapshots = snaps
        self.servicer.model = model
        if not self.servicer.draining:
            await self._set_health(health_pb2.HealthCheckResponse.SERVING)
            self.metrics.serving.set(1)
        info = model.info
        self.metrics.model_info.labels(
            checkpoint_id=info.checkpoint_id, preset=info.preset, runtime=info.runtime, precision=info.precision
        ).set(1)
        log.info(
            "model ready in %.1f s: preset=%s checkpoint=%s image=%d chunk=%d runtime=%s precision=%s",
            time.perf_counter() - t0,
            info.preset,
            info.checkpoint_id,
            info.image_height,
            info.chunk_length,
            info.runtime,
            info.precision,
        )
        self._ready.set()

    async def _limit_episodes(self) -> EpisodeCapacity:
        """Measure one episode's state and the memory budget, and hold at most the episodes that fit
        (``capacity``); CapacityError when not even one does."""
        s = self.settings
        cap = await self.batcher.call(lambda p: measure_capacity(p, s.memory_budget_bytes, s.max_episodes, s.max_batch))
        m = self.metrics
        m.episode_state_bytes.set(cap.state_bytes)
        m.memory_budget_bytes.set(cap.budget_bytes)
        if cap.limit < 1:
            raise CapacityError(
                f"not one episode fits in memory: {cap.figures()}; free memory, lower --max-batch, or set "
                "--memory-budget-bytes"
            )
        self.store.set_limit(cap.limit, cap.why_limited())
        m.episode_limit.set(cap.limit)
        (log.warning if cap.memory_bound else log.info)("%s", cap.describe())
        return cap

    async def wait_ready(self) -> None:
        """Wait until the policy is loaded; RuntimeError if loading failed."""
        await self._ready.wait()
        if self.load_error is not None:
            raise RuntimeError(f"could not load the policy: {self.load_error}") from self.load_error

    async def _reaper(self) -> None:
        interval = max(0.05, min(1.0, self.settings.episode_idle_timeout_s / 4))
        while True:
            await asyncio.sleep(interval)
            try:
                for ep in self.store.reap():
                    self.metrics.episodes_expired.inc()
                    self.batcher.forget(ep.episode_id)
                    if self.servicer.snapshots is not None:
                        self.servicer.snapshots.delete(ep.episode_id)
                    log.info(
                        "episode %s expired after %g s idle (%d steps)",
                        ep.episode_id,
                        self.settings.episode_idle_timeout_s,
                        ep.steps,
                    )
            except Exception:
                log.exception("episode reaper failed")

    async def drain(self, grace: Optional[float] = None, delay: Optional[float] = None) -> None:
        """Graceful stop: NOT_SERVING + no new episodes; after ``delay`` s close streams once their current
        step is answered; wait for in-flight calls up to ``grace`` s, stretched to ``DRAIN_STEP_FACTOR`` times the
        longest step seen (:func:`drain_wait_s`); write the live episodes' snapshots (with ``--state-dir``) after
        their in-flight steps, waiting as long; stop the worker and the metrics server."""
        if self.server is None or self._stopped.is_set():
            return
        grace = self.settings.drain_grace_s if grace is None else grace
        delay = self.settings.drain_delay_s if delay is None else delay
        if self.servicer.draining:
            await self._stopped.wait()
            return
        self.servicer.draining = True
        log.info("draining: no new episodes; %d live episode(s)", len(self.store))
        self.metrics.serving.set(0)
        await self.health.enter_graceful_shutdown()
        if delay > 0:
            try:
                await asyncio.wait_for(self._skip_delay.wait(), delay)
            except asyncio.TimeoutError:
                pass  # the delay ran out: close the streams now
        self.servicer.streams_closing.set()
        wait = drain_wait_s(grace, self.batcher.longest_batch_s)
        if wait > grace:
            log.info(
                "draining: waiting up to %.1f s for in-flight steps (%g x the longest step, %.1f s; "
                "--drain-grace-s %g)",
                wait,
                DRAIN_STEP_FACTOR,
                self.batcher.longest_batch_s,
                grace,
            )
        await self.server.stop(wait)
        for t in self._tasks:
            t.cancel()
        if self.servicer.snapshots is not None:
            try:
                await write_snapshots(self.servicer.snapshots, self.store, max(1.0, wait))
            except Exception:
                log.exception("writing the episode snapshots failed")
        await asyncio.get_running_loop().run_in_executor(None, self.batcher.stop)
        self.metrics.stop_http()
        log.info("drained and stopped")
        self._stopped.set()

    def skip_drain_delay(self) -> None:
        """End the drain delay now (a second SIGTERM / SIGINT does this)."""
        self._skip_delay.set()

    async def wait_stopped(self) -> None:
        await self._stopped.wait()
