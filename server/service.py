"""The gRPC policy service: servicer, auth interceptor, health, reflection, TLS, drain.

``PolicyServer`` wires everything together on one asyncio loop:

- ``PolicyServicer`` implements the six RPCs of ``atlasvla.v1.PolicyService``;
- ``AuthInterceptor`` rejects calls without a known bearer token (UNAUTHENTICATED); the servicer maps the
  token to a robot id and refuses another robot's episode (PERMISSION_DENIED);
- ``grpc.health.v1`` reports NOT_SERVING while the model loads and while draining; reflection is on;
- ``Batcher`` owns the model on one worker thread; ``EpisodeStore`` holds the episodes and reaps idle ones;
- ``drain()`` (SIGTERM in ``atlasvla serve``): stop accepting episodes, finish in-flight steps, stop.

No traceback reaches a client: a ``ServiceError`` becomes its status code and message; anything else is
logged with the episode id and answered INTERNAL with a short message.
"""

from __future__ import annotations

import asyncio
import logging
import time
from importlib import metadata
from typing import Any, Callable, Optional

import grpc
from grpc_health.v1 import health, health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection

from atlasvla_client._proto import policy_pb2, policy_pb2_grpc
from atlasvla_client.tensors import numpy_to_tensor

from .batcher import Batcher, BatcherStopped
from .episodes import Episode, EpisodeStore, latency_summary
from .errors import ServiceError, unavailable
from .metrics import ServiceMetrics
from .settings import ServerSettings, load_auth_tokens
from .validation import check_message_size, validate_start, validate_step

__all__ = ["PolicyServer", "PolicyServicer", "AuthInterceptor", "SERVICE_NAME", "load_policy"]

log = logging.getLogger("atlasvla.server")

SERVICE_NAME = policy_pb2.DESCRIPTOR.services_by_name["PolicyService"].full_name  # "atlasvla.v1.PolicyService"
_SERVICE_PREFIX = f"/{SERVICE_NAME}/"
ANONYMOUS = "anonymous"

try:
    SERVER_VERSION = metadata.version("atlasvla")
except metadata.PackageNotFoundError:  # pragma: no cover - source tree without install
    SERVER_VERSION = "0.0.0+unknown"


def load_policy(settings: ServerSettings):
    """Build the policy the settings ask for (runs on the inference worker thread)."""
    from atlasvla.model.policy import AtlasPolicy

    if settings.checkpoint:
        return AtlasPolicy.from_checkpoint(settings.checkpoint, device="cpu")
    if settings.preset:
        return AtlasPolicy.from_preset(settings.preset, seed=settings.seed)
    return AtlasPolicy.default()


def _bearer(metadata_items) -> Optional[str]:
    for item in metadata_items or ():
        key, value = item[0], item[1]
        if key == "authorization":
            if isinstance(value, bytes):
                value = value.decode("latin-1")
            parts = value.split(None, 1)
            if len(parts) == 2 and parts[0].lower() == "bearer":
                return parts[1].strip()
            return None
    return None


class AuthInterceptor(grpc.aio.ServerInterceptor):
    """Rejects PolicyService calls without a known bearer token. Health and reflection stay open (probes)."""

    def __init__(self, tokens: dict[str, str], metrics: ServiceMetrics) -> None:
        self.tokens = tokens
        self.metrics = metrics

    def _deny(self, method: str, message: str):
        metrics = self.metrics

        async def unary(request, context):
            metrics.error(grpc.StatusCode.UNAUTHENTICATED)
            await context.abort(grpc.StatusCode.UNAUTHENTICATED, message)

        async def stream(request_iterator, context):
            metrics.error(grpc.StatusCode.UNAUTHENTICATED)
            await context.abort(grpc.StatusCode.UNAUTHENTICATED, message)

        if method.endswith("/StreamSteps"):
            return grpc.stream_stream_rpc_method_handler(stream)
        return grpc.unary_unary_rpc_method_handler(unary)

    async def intercept_service(self, continuation, handler_call_details):
        method = handler_call_details.method
        if method.startswith(_SERVICE_PREFIX):
            token = _bearer(handler_call_details.invocation_metadata)
            if token is None:
                return self._deny(method, "missing bearer token (metadata 'authorization: Bearer <token>')")
            if token not in self.tokens:
                return self._deny(method, "unknown bearer token")
        return await continuation(handler_call_details)


class PolicyServicer(policy_pb2_grpc.PolicyServiceServicer):
    def __init__(
        self,
        settings: ServerSettings,
        batcher: Batcher,
        store: EpisodeStore,
        metrics: ServiceMetrics,
        tokens: Optional[dict[str, str]],
    ) -> None:
        self.settings = settings
        self.batcher = batcher
        self.store = store
        self.metrics = metrics
        self.tokens = tokens
        self.policy: Any = None
        self.server_info: Optional[policy_pb2.ServerInfo] = None
        self.observation_cls: Any = None
        self.spec_cls: Any = None
        self.chunk_len = 16
        self.world_capacity = 1
        self.ego_capacity = 1
        self.draining = False
        self.streams_closing = asyncio.Event()
        self._orphans: set[asyncio.Task] = set()

    # -- setup ------------------------------------------------------------------------------------
    def set_policy(self, policy: Any) -> None:
        from atlasvla.model.policy import EpisodeSpec, Observation

        self.observation_cls = Observation
        self.spec_cls = EpisodeSpec
        cfg = policy.config
        self.chunk_len = int(cfg.chunk_len)
        self.world_capacity = int(cfg.world_capacity)
        self.ego_capacity = int(cfg.ego_len)
        asp = policy.action_space()
        mode = str(asp.get("mode", "delta_ee")).lower()
        info = policy_pb2.ServerInfo(
            server_version=SERVER_VERSION,
            preset=str(cfg.preset),
            checkpoint_id=str(policy.checkpoint_id),
            action_space=policy_pb2.ActionSpace(
                dimension_names=list(asp["names"]),
                mode=policy_pb2.ACTION_MODE_ABSOLUTE_EE if "abs" in mode else policy_pb2.ACTION_MODE_DELTA_EE,
                frame=str(asp.get("frame", "base")),
                rotation=str(asp.get("rotation", "rotation_vector")),
                gripper_convention=str(asp.get("gripper", "")),
                low=[float(v) for v in asp.get("low", [])],
                high=[float(v) for v in asp.get("high", [])],
            ),
            chunk_length=self.chunk_len,
            image_height=int(cfg.image_size),
            image_width=int(cfg.image_size),
            max_episodes=self.settings.max_episodes,
            max_message_bytes=self.settings.max_message_bytes,
            image_encodings=["jpeg", "png", "raw"],
            uses_sensor_depth=True,
            world_capacity=self.world_capacity,
            voxel_size=float(cfg.voxel_size),
            ego_capacity=self.ego_capacity,
            ddim_steps=int(cfg.ddim_steps),
            cfg_scale=float(cfg.cfg_scale),
            ablations=list(cfg.ablations()),
        )
        self.server_info = info
        self.policy = policy

    # -- helpers ----------------------------------------------------------------------------------
    def identity(self, context) -> str:
        if self.tokens is not None:
            token = _bearer(context.invocation_metadata())
            robot = self.tokens.get(token or "")
            if robot is None:  # the interceptor already rejects these; belt and braces
                raise ServiceError(grpc.StatusCode.UNAUTHENTICATED, "missing or unknown bearer token")
            return robot
        if self.settings.tls_client_ca:
            try:
                ac = context.auth_context()
                cn = ac.get("x509_common_name") or ac.get("x509_subject_alternative_name")
                if cn:
                    v = cn[0]
                    return v.decode() if isinstance(v, bytes) else str(v)
            except Exception:  # pragma: no cover
                pass
        return ANONYMOUS

    def _require_ready(self) -> None:
        if self.policy is None:
            raise unavailable("model is loading; retry shortly (health reports SERVING when ready)")

    async def _fail(self, context, exc: BaseException, method: str, episode_id: str = "") -> None:
        if isinstance(exc, ServiceError):
            code, msg = exc.code, exc.message
        elif isinstance(exc, BatcherStopped):
            code, msg = grpc.StatusCode.UNAVAILABLE, "server is shutting down"
        else:
            log.error("internal error in %s (episode %s)", method, episode_id or "-", exc_info=exc)
            code = grpc.StatusCode.INTERNAL
            msg = f"internal error in {method}" + (f" for episode {episode_id}" if episode_id else "")
            msg += "; the episode is unchanged (see server logs)"
        self.metrics.error(code)
        await context.abort(code, msg)

    # -- RPCs -------------------------------------------------------------------------------------
    async def GetServerInfo(self, request, context):
        try:
            self.identity(context)
            self._require_ready()
            return self.server_info
        except Exception as exc:
            err = exc
        await self._fail(context, err, "GetServerInfo")

    async def StartEpisode(self, request, context):
        try:
            return await self._start(request, context)
        except Exception as exc:
            err = exc
        await self._fail(context, err, "StartEpisode")

    async def _start(self, request, context):
        identity = self.identity(context)
        self._require_ready()
        if self.draining:
            raise unavailable("server is draining and accepts no new episodes; start it on another replica")
        v = validate_start(request)
        self.store.reserve()
        try:
            spec = self.spec_cls(
                instruction=v.instruction,
                fx=v.fx,
                fy=v.fy,
                cx=v.cx,
                cy=v.cy,
                width=v.width,
                height=v.height,
                hand_to_camera=v.hand_to_camera,
                seed=v.seed,
            )
            state = await self.batcher.call(lambda p: p.new_state([spec]))
            now = self.store.clock()
            robot_id = identity if self.tokens is not None else (v.robot_id or identity)
            ep = Episode(
                episode_id=self.store.new_id(),
                owner=identity,
                robot_id=robot_id,
                instruction=v.instruction,
                hw=(v.height, v.width),
                spec=spec,
                state=state,
                created=now,
                created_wall=time.time(),
                last_seen=now,
                world_capacity=self.world_capacity,
            )
        except BaseException:
            self.store.release_reservation()
            raise
        self.store.add(ep)
        self.metrics.episodes_started.inc()
        log.info(
            "episode %s started by %s (%dx%d, seed %d): %r",
            ep.episode_id,
            robot_id,
            v.width,
            v.height,
            v.seed,
            v.instruction[:80],
        )
        return policy_pb2.StartEpisodeResponse(
            episode_id=ep.episode_id, server=self.server_info, idle_timeout_s=self.store.idle_timeout_s
        )

    async def Step(self, request, context):
        t_recv = time.perf_counter()
        try:
            identity = self.identity(context)
            return await self._step_shielded(request, identity, t_recv)
        except Exception as exc:
            err = exc
        await self._fail(context, err, "Step", request.episode_id)

    async def StreamSteps(self, request_iterator, context):
        try:
            identity = self.identity(context)
        except Exception as exc:
            await self._fail(context, exc, "StreamSteps")
            return
        closing = asyncio.ensure_future(self.streams_closing.wait())
        try:
            while True:
                read = asyncio.ensure_future(context.read())
                done, _ = await asyncio.wait((read, closing), return_when=asyncio.FIRST_COMPLETED)
                if closing in done:  # draining: the previous step was answered; take no more
                    read.cancel()
                    self.metrics.error(grpc.StatusCode.UNAVAILABLE)
                    await context.abort(grpc.StatusCode.UNAVAILABLE, "server is draining; stream closed")
                    return
                request = read.result()
                if request is grpc.aio.EOF:
                    return
                t_recv = time.perf_counter()
                try:
                    response = await self._step_shielded(request, identity, t_recv)
                except Exception as exc:
                    await self._fail(context, exc, "StreamSteps", request.episode_id)
                    return
                await context.write(response)
        finally:
            closing.cancel()

    async def EndEpisode(self, request, context):
        try:
            identity = self.identity(context)
            ep = self.store.get(request.episode_id, identity)
            async with ep.lock:  # let an in-flight step finish first
                if ep.closed:
                    raise ServiceError(grpc.StatusCode.NOT_FOUND, f"episode {ep.episode_id} has ended")
                ep.closed = True
                self.store.remove(ep.episode_id)
            self.batcher.forget(ep.episode_id)
            self.metrics.episodes_ended.inc()
            duration = self.store.clock() - ep.created
            resp = policy_pb2.EndEpisodeResponse(
                episode_id=ep.episode_id,
                steps=ep.steps,
                duration_s=duration,
                latency=policy_pb2.LatencySummary(**latency_summary(ep.latencies_ms)),
            )
            if request.HasField("success"):
                resp.success = request.success
            log.info(
                "episode %s ended after %d steps (%.1f s, success=%s)",
                ep.episode_id,
                ep.steps,
                duration,
                request.success if request.HasField("success") else "unknown",
            )
            return resp
        except Exception as exc:
            err = exc
        await self._fail(context, err, "EndEpisode", request.episode_id)

    async def GetWorldState(self, request, context):
        try:
            identity = self.identity(context)
            self._require_ready()
            ep = self.store.get(request.episode_id, identity)
            ep.busy += 1
            try:
                async with ep.lock:
                    state = ep.state
                    step = ep.next_step - 1
                wm = await self.batcher.call(lambda p: p.world_map(state, 0))
            finally:
                ep.busy -= 1
                ep.last_seen = self.store.clock()
            import numpy as np

            return policy_pb2.WorldState(
                episode_id=ep.episode_id,
                voxel_size=float(wm["voxel_size"]),
                step_index=step,
                centers=numpy_to_tensor(np.asarray(wm["centers"], dtype=np.float32).reshape(-1, 3)),
                weights=numpy_to_tensor(np.asarray(wm["weights"], dtype=np.float32).reshape(-1)),
                last_seen=numpy_to_tensor(np.asarray(wm["last_seen"], dtype=np.int64).reshape(-1)),
                anchored=numpy_to_tensor(np.asarray(wm["anchored"]).astype(np.uint8).reshape(-1)),
                capacity=int(wm.get("capacity", self.world_capacity)),
                centroids=numpy_to_tensor(np.asarray(wm["centroids"], dtype=np.float32).reshape(-1, 3)),
            )
        except Exception as exc:
            err = exc
        await self._fail(context, err, "GetWorldState", request.episode_id)

    # -- stepping ---------------------------------------------------------------------------------
    async def _step_shielded(self, request, identity: str, t_recv: float):
        """Run the step in its own task: a cancelled call (client gone) still commits the step, so the
        episode stays consistent and a retry of the same step_index gets the stored answer."""
        task = asyncio.ensure_future(self._step(request, identity, t_recv))
        try:
            return await asyncio.shield(task)
        except asyncio.CancelledError:
            if not task.done():
                self._orphans.add(task)
                task.add_done_callback(self._orphan_done)
            raise

    def _orphan_done(self, task: asyncio.Task) -> None:
        self._orphans.discard(task)
        if not task.cancelled() and task.exception() is not None:
            exc = task.exception()
            if not isinstance(exc, ServiceError):
                log.error("step of a disconnected caller failed", exc_info=exc)

    async def _step(self, req, identity: str, t_recv: float):
        self._require_ready()
        ep = self.store.get(req.episode_id, identity)
        ep.busy += 1
        try:
            async with ep.lock:
                if ep.closed:  # ended (or reaped) while this call waited for the episode
                    raise ServiceError(grpc.StatusCode.NOT_FOUND, f"episode {ep.episode_id} has ended")
                idx = int(req.step_index)
                if idx == ep.next_step - 1 and ep.last_response is not None:
                    self.metrics.replays.inc()
                    replay = policy_pb2.StepResponse()
                    replay.CopyFrom(ep.last_response)
                    replay.replayed = True
                    return replay
                if idx != ep.next_step:
                    if ep.next_step == 0:
                        hint = "the first step_index must be 0"
                    else:
                        hint = f"expected {ep.next_step} (or {ep.next_step - 1} to replay the last response)"
                    raise ServiceError(
                        grpc.StatusCode.FAILED_PRECONDITION,
                        f"step_index {idx} is out of order for episode {ep.episode_id}: {hint}",
                    )
                check_message_size(req, self.settings.max_message_bytes)
                self.batcher.incoming(1)
                try:
                    v = validate_step(req, ep.hw)
                finally:
                    self.batcher.incoming(-1)
                obs = self.observation_cls(rgb=v.rgb, depth=v.depth, ee_pose=v.ee_pose, gripper=v.gripper, step=idx)
                t_valid = time.perf_counter()
                res = await self.batcher.step(ep.state, obs, key=ep.episode_id)
                resp = self._response(ep, idx, res, t_recv, t_valid)
                # commit
                ep.state = res.state
                ep.next_step = idx + 1
                ep.last_response = resp
                ep.world_tokens = res.world_tokens
                ep.latencies_ms.append(resp.timing.total_ms)
                self.store.touch_stats()  # occupancy gauges
                m = self.metrics
                m.steps.inc()
                m.step_latency.observe(resp.timing.total_ms / 1000.0)
                m.step_queue.observe(res.queue_s)
                m.step_model.observe(res.model_s)
                m.step_preprocess.observe(t_valid - t_recv)
                return resp
        finally:
            ep.busy -= 1
            ep.last_seen = self.store.clock()

    def _response(self, ep: Episode, idx: int, res, t_recv: float, t_valid: float):
        resp = policy_pb2.StepResponse(episode_id=ep.episode_id, step_index=idx)
        rows = res.actions.tolist()
        for i, row in enumerate(rows):
            a = resp.actions.add()
            a.step_index = idx + i
            a.values.extend(row)
        validate_ms = (t_valid - t_recv) * 1000.0
        model_wall_ms = res.model_s * 1000.0
        model_pre = min(res.model_preprocess_ms, model_wall_ms)
        t = resp.timing
        t.queue_ms = res.queue_s * 1000.0
        t.preprocess_ms = validate_ms + model_pre
        t.model_ms = model_wall_ms - model_pre
        t.batch_size = res.batch_size
        t.total_ms = (time.perf_counter() - t_recv) * 1000.0
        mem = resp.memory
        mem.world_tokens = res.world_tokens
        mem.world_capacity = self.world_capacity
        mem.world_anchored = res.world_anchored
        mem.ego_entries = res.ego_entries
        mem.ego_capacity = self.ego_capacity
        return resp


class PolicyServer:
    """The whole service on the running asyncio loop.

    ``await start()`` binds the ports (``port`` / ``metrics_port`` hold the bound values, useful with 0) and
    loads the model on the inference worker in the background (health NOT_SERVING until it is ready);
    ``await wait_ready()`` waits for the model; ``await drain()`` shuts down gracefully.
    """

    def __init__(
        self,
        settings: ServerSettings,
        *,
        policy: Any = None,
        loader: Optional[Callable[[], Any]] = None,
    ) -> None:
        self.settings = settings
        self.metrics = ServiceMetrics()
        if policy is not None:
            loader = lambda: policy  # noqa: E731
        self._loader = loader or (lambda: load_policy(settings))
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
        self.servicer: Optional[PolicyServicer] = None
        self.health = health.aio.HealthServicer()
        self.server: Optional[grpc.aio.Server] = None
        self.port: Optional[int] = None
        self.metrics_port: Optional[int] = None
        self._tasks: list[asyncio.Task] = []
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

    async def _set_health(self, status) -> None:
        await self.health.set("", status)
        await self.health.set(SERVICE_NAME, status)

    async def start(self) -> None:
        s = self.settings
        transport_limit = s.max_message_bytes + max(1024 * 1024, s.max_message_bytes // 4)
        options = [
            ("grpc.max_receive_message_length", transport_limit),
            ("grpc.max_send_message_length", 64 * 1024 * 1024),
            ("grpc.so_reuseport", 0),
            ("grpc.keepalive_permit_without_calls", 1),
            ("grpc.http2.min_ping_interval_without_data_ms", 5000),
        ]
        interceptors = [AuthInterceptor(self.tokens, self.metrics)] if self.tokens is not None else []
        self.server = grpc.aio.server(options=options, interceptors=interceptors)
        self.servicer = PolicyServicer(s, self.batcher, self.store, self.metrics, self.tokens)
        policy_pb2_grpc.add_PolicyServiceServicer_to_server(self.servicer, self.server)
        health_pb2_grpc.add_HealthServicer_to_server(self.health, self.server)
        reflection.enable_server_reflection((SERVICE_NAME, health.SERVICE_NAME, reflection.SERVICE_NAME), self.server)
        await self._set_health(health_pb2.HealthCheckResponse.NOT_SERVING)
        addr = f"{s.host}:{s.port}"
        if s.tls:
            with open(s.tls_key, "rb") as f:
                key = f.read()
            with open(s.tls_cert, "rb") as f:
                cert = f.read()
            ca = None
            if s.tls_client_ca:
                with open(s.tls_client_ca, "rb") as f:
                    ca = f.read()
            creds = grpc.ssl_server_credentials([(key, cert)], root_certificates=ca, require_client_auth=ca is not None)
            self.port = self.server.add_secure_port(addr, creds)
        else:
            self.port = self.server.add_insecure_port(addr)
        if not self.port:
            raise RuntimeError(f"could not bind {addr}")
        self.metrics_port = self.metrics.start_http(s.metrics_port, s.metrics_host or s.host)
        await self.server.start()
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
        t0 = time.perf_counter()
        try:
            policy = await self.batcher.wait_loaded()
            self.servicer.set_policy(policy)
        except BaseException as exc:
            self.load_error = exc
            log.error("could not load the policy: %s", exc)
            self._ready.set()
            return
        if not self.servicer.draining:
            await self._set_health(health_pb2.HealthCheckResponse.SERVING)
            self.metrics.serving.set(1)
        info = self.servicer.server_info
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
            except Exception:  # pragma: no cover
                log.exception("episode reaper failed")

    async def drain(self, grace: Optional[float] = None, delay: Optional[float] = None) -> None:
        """Graceful stop: NOT_SERVING + no new episodes; after ``delay`` s close streams once their current
        step is answered; wait up to ``grace`` s for in-flight calls; stop the worker and the metrics server."""
        if self.servicer is None or self._stopped.is_set():
            return
        grace = self.settings.drain_grace_s if grace is None else grace
        delay = self.settings.drain_delay_s if delay is None else delay
        if not self.servicer.draining:
            self.servicer.draining = True
            log.info("draining: no new episodes; %d live episode(s)", len(self.store))
            self.metrics.serving.set(0)
            await self.health.enter_graceful_shutdown()
            if delay > 0:
                try:
                    await asyncio.wait_for(self._skip_delay.wait(), delay)
                except asyncio.TimeoutError:
                    pass
            self.servicer.streams_closing.set()
            await self.server.stop(grace)
            for t in self._tasks:
                t.cancel()
            await asyncio.get_running_loop().run_in_executor(None, self.batcher.stop)
            self.metrics.stop_http()
            log.info("drained and stopped")
            self._stopped.set()
        else:
            await self._stopped.wait()

    def skip_drain_delay(self) -> None:
        """End the drain delay now (a second SIGTERM / SIGINT does this)."""
        self._skip_delay.set()

    async def wait_stopped(self) -> None:
        await self._stopped.wait()
