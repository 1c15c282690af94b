"""The whole service on one asyncio loop: bind, load the policy, health, reaper, drain and stop.

``PolicyServer`` wires the pieces together:

- ``PolicyServicer`` (``servicer``) answers the six RPCs of ``atlasvla.v1.PolicyService``;
- ``AuthInterceptor`` (``auth``) rejects calls without a known bearer token when a tokens file is set;
- ``grpc.health.v1`` reports NOT_SERVING while the model loads and while draining; reflection is on;
- ``Batcher`` loads the policy and owns it on one worker thread; ``EpisodeStore`` holds the episodes and the
  reaper drops idle ones;
- ``drain()`` (SIGTERM in ``atlasvla serve``): stop accepting episodes, finish in-flight steps, stop.
"""

from __future__ import annotations

import asyncio
import logging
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
from .episodes import EpisodeStore
from .metrics import ServiceMetrics
from .servicer import SERVICE_NAME, PolicyServicer, ServedModel
from .settings import ServerSettings, load_auth_tokens

__all__ = ["PolicyServer", "load_policy"]

log = logging.getLogger("atlasvla.server")


def load_policy(settings: ServerSettings) -> AtlasPolicy:
    """The policy the settings ask for: ``checkpoint``, else an untrained ``preset``, else the bundled default."""
    if settings.checkpoint:
        return AtlasPolicy.from_checkpoint(settings.checkpoint, device="cpu")
    if settings.preset:
        return AtlasPolicy.from_preset(settings.preset, seed=settings.seed)
    return AtlasPolicy.default()


def _server_credentials(settings: ServerSettings) -> grpc.ServerCredentials:
    """TLS credentials from the PEM files of the settings; client certificates required when a CA is set."""
    if settings.tls_cert is None or settings.tls_key is None:
        raise ValueError("TLS needs both --tls-cert and --tls-key")
    key = Path(settings.tls_key).read_bytes()
    cert = Path(settings.tls_cert).read_bytes()
    ca = Path(settings.tls_client_ca).read_bytes() if settings.tls_client_ca else None
    return grpc.ssl_server_credentials([(key, cert)], root_certificates=ca, require_client_auth=ca is not None)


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
        if policy is not None:
            built = policy
            self._loader: Callable[[], AtlasPolicy] = lambda: built
        elif loader is not None:
            self._loader = loader
        else:
            self._loader = lambda: load_policy(settings)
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
        interceptors = [AuthInterceptor(self.tokens, self.metrics, SERVICE_NAME)] if self.tokens is not None else []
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
        self.metrics_port = self.metrics.start_http(s.metrics_port, s.metrics_host or s.host)
        await server.start()
        self.batcher.start()
        self._tasks.append(asyncio.ensure_future(self._load()))
        self._tasks.append(asyncio.ensure_future(self._reaper()))
        log.info(
            "listening on %s (%s%s%s); metrics %s; max_batch=%d max_wait=%.1fms max_episodes=%d idle_timeout=%gs",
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
            model = ServedModel.describe(await self.batcher.wait_loaded(), self.settings)
        except BaseException as exc:
            self.load_error = exc
            log.error("could not load the policy: %s", exc)
            self._ready.set()
            return
        self.servicer.model = model
        if not self.servicer.draining:
            await self._set_health(health_pb2.HealthCheckResponse.SERVING)
            self.metrics.serving.set(1)
        info = model.info
        log.info(
            "model ready in %.1f s: preset=%s checkpoint=%s image=%d chunk=%d",
            time.perf_counter() - t0,
            info.preset,
            info.checkpoint_id,
            info.image_height,
            info.chunk_length,
        )
        self._ready.set()

    async def wait_ready(self) -> None:
        """Wait until the policy is loaded; RuntimeError if loading failed."""
        await self._ready.wait()
        if self.load_error is not None:
            raise RuntimeError(f"policy failed to load: {self.load_error}") from self.load_error

    async def _reaper(self) -> None:
        interval = max(0.05, min(1.0, self.settings.episode_idle_timeout_s / 4))
        while True:
            await asyncio.sleep(interval)
            try:
                for ep in self.store.reap():
                    self.metrics.episodes_expired.inc()
                    self.batcher.forget(ep.episode_id)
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
        step is answered; wait up to ``grace`` s for in-flight calls; stop the worker and the metrics server."""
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
        await self.server.stop(grace)
        for t in self._tasks:
            t.cancel()
        await asyncio.get_running_loop().run_in_executor(None, self.batcher.stop)
        self.metrics.stop_http()
        log.info("drained and stopped")
        self._stopped.set()

    def skip_drain_delay(self) -> None:
        """End the drain delay now (a second SIGTERM / SIGINT does this)."""
        self._skip_delay.set()

    async def wait_stopped(self) -> None:
        await self._stopped.wait()
