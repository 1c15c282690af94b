"""The six RPCs of ``atlasvla.v1.PolicyService``: server info, episodes, steps (unary and streamed), world state.

Each handler resolves the caller's identity (``auth.caller_identity``), validates the request
(``validation``), and reaches the model only through the ``Batcher``. No traceback reaches a client: a
``ServiceError`` becomes its status code and message; anything else is logged with the episode id and
answered INTERNAL with a short message.

Steps are idempotent per ``step_index``: a retry of the last committed index gets the stored response
(``replayed``), and a step whose caller went away still commits, so a retry finds it.
"""

from __future__ import annotations

import asyncio
import functools
import logging
import time
from dataclasses import dataclass
from importlib import metadata
from typing import Any, AsyncIterator, Awaitable, Callable, NoReturn, Optional, TypeVar

import grpc
import numpy as np

from atlasvla.model.policy import AtlasPolicy
from atlasvla_client._proto import policy_pb2, policy_pb2_grpc
from atlasvla_client.latency import latency_summary
from atlasvla_client.tensors import numpy_to_tensor

from .auth import caller_identity
from .batcher import Batcher, BatcherStopped, InferenceResult
from .episode_store import EpisodeStore, LiveEpisode
from .errors import ServiceError, unavailable
from .metrics import ServiceMetrics
from .settings import ServerSettings
from .snapshots import SnapshotStore
from .validation import check_message_size, validate_start, validate_step

__all__ = ["PolicyServicer", "ServedModel", "SERVICE_NAME", "server_version"]

log = logging.getLogger("atlasvla.server")

#: Full name of the service, ``atlasvla.v1.PolicyService``.
SERVICE_NAME: str = policy_pb2.DESCRIPTOR.services_by_name["PolicyService"].full_name


def server_version() -> str:
    """The installed ``atlasvla`` distribution's version (``0.0.0+unknown`` in a source tree without install)."""
    try:
        return metadata.version("atlasvla")
    except metadata.PackageNotFoundError:
        return "0.0.0+unknown"


@dataclass(frozen=True)
class ServedModel:
    """The loaded policy and what the service tells clients about it."""

    policy: AtlasPolicy
    info: policy_pb2.ServerInfo

    @property
    def chunk_len(self) -> int:
        return int(self.info.chunk_length)

    @property
    def world_capacity(self) -> int:
        return int(self.info.world_capacity)

    @property
    def ego_capacity(self) -> int:
        return int(self.info.ego_capacity)

    @classmethod
    def describe(cls, policy: AtlasPolicy, settings: ServerSettings, max_episodes: Optional[int] = None) -> ServedModel:
        """``policy`` with its ``ServerInfo`` (action space, image size, memory capacities, service limits);
        ``max_episodes``: the episode limit in force (default ``--max-episodes``)."""
        from atlasvla.model.onnx_runtime import describe as describe_runtime

        cfg = policy.config
        asp = policy.action_space()
        runtime = describe_runtime(policy)
        mode = str(asp.get("mode", "delta_ee")).lower()
        info = policy_pb2.ServerInfo(
            server_version=server_version(),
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
            chunk_length=int(cfg.chunk_len),
            execute_steps=cfg.executed_per_chunk,
            image_height=int(cfg.image_size),
            image_width=int(cfg.image_size),
            max_episodes=settings.max_episodes if max_episodes is None else max_episodes,
            max_message_bytes=settings.max_message_bytes,
            image_encodings=["jpeg", "png", "raw"],
            uses_sensor_depth=True,
            world_capacity=int(cfg.world_capacity),
            voxel_size=float(cfg.voxel_size),
            ego_capacity=int(cfg.ego_len),
            ddim_steps=int(cfg.ddim_steps),
            cfg_scale=float(cfg.cfg_scale),
            noise_scale=float(cfg.noise_scale),
            ablations=list(cfg.ablations()),
            runtime=runtime["runtime"],
            precision=runtime["precision"],
        )
        return cls(policy=policy, info=info)


_Req = TypeVar("_Req")
_Resp = TypeVar("_Resp")


def unary_rpc(
    body: Callable[[Any, _Req, grpc.aio.ServicerContext], Awaitable[_Resp]],
) -> Callable[[Any, _Req, grpc.aio.ServicerContext], Awaitable[_Resp]]:
    """A unary RPC from its body: an exception ends the call with the status `PolicyServicer._fail` maps it to
    (named after the method, with the request's episode id when it has one)."""

    @functools.wraps(body)
    async def rpc(self: Any, request: _Req, context: grpc.aio.ServicerContext) -> _Resp:
        try:
            return await body(self, request, context)
        except Exception as exc:
            err = exc  # abort outside the handler: the status, not a chained traceback
        await self._fail(context, err, body.__name__, getattr(request, "episode_id", ""))
        raise AssertionError("unreachable: _fail raises")

    return rpc


class PolicyServicer(policy_pb2_grpc.PolicyServiceServicer):
    """The RPC handlers. ``model`` is None until the policy has loaded (calls get UNAVAILABLE meanwhile);
    ``draining`` refuses new episodes; ``streams_closing`` ends open streams after their current step;
    ``snapshots`` (with ``--state-dir``) gets every ``--snapshot-every-steps``-th step and the ended episodes."""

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
        self.model: Optional[ServedModel] = None
        self.snapshots: Optional[SnapshotStore] = None
        self.draining = False
        self.streams_closing = asyncio.Event()
        self._orphans: set[asyncio.Task[policy_pb2.StepResponse]] = set()

    # -- helpers ----------------------------------------------------------------------------------
    def identity(self, context: grpc.aio.ServicerContext) -> str:
        return caller_identity(context, self.tokens, mtls=bool(self.settings.tls_client_ca))

    def _ready(self) -> ServedModel:
        if self.model is None:
            raise unavailable("model is loading; retry shortly (health reports SERVING when ready)")
        return self.model

    async def _fail(
        self, context: grpc.aio.ServicerContext, exc: BaseException, method: str, episode_id: str = ""
    ) -> NoReturn:
        """End the call with ``exc``'s status (INTERNAL, logged, for anything not a ServiceError)."""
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
        raise AssertionError("context.abort returned instead of raising")

    # -- RPCs: the unary ones are `unary_rpc` of their bodies --------------------------------------
    @unary_rpc
    async def GetServerInfo(
        self, request: policy_pb2.GetServerInfoRequest, context: grpc.aio.ServicerContext
    ) -> policy_pb2.ServerInfo:
        self.identity(context)
        return self._ready().info

    @unary_rpc
    async def StartEpisode(
        self, request: policy_pb2.StartEpisodeRequest, context: grpc.aio.ServicerContext
    ) -> policy_pb2.StartEpisodeResponse:
        identity = self.identity(context)
        model = self._ready()
        if self.draining:
            raise unavailable("server is draining and accepts no new episodes; start it on another replica")
        spec = validate_start(request)
        self.store.reserve()
        try:
            state = await self.batcher.call_aside(lambda p: p.new_state([spec]))  # not behind a long batch
            now = self.store.clock()
            ep = LiveEpisode(
                episode_id=self.store.new_id(),
                owner=identity,
                robot_id=identity if self.tokens is not None else (request.robot_id or identity),
                spec=spec,
                state=state,
                created=now,
                last_seen=now,
                world_capacity=model.world_capacity,
            )
        except BaseException:
            self.store.release_reservation()
            raise
        self.store.add(ep)
        self.metrics.episodes_started.inc()
        log.info(
            "episode %s started by %s (%dx%d, seed %d): %r",
            ep.episode_id,
            ep.robot_id,
            spec.width,
            spec.height,
            spec.seed,
            spec.instruction[:80],
        )
        return policy_pb2.StartEpisodeResponse(
            episode_id=ep.episode_id, server=model.info, idle_timeout_s=self.store.idle_timeout_s
        )

    @unary_rpc
    async def Step(self, request: policy_pb2.StepRequest, context: grpc.aio.ServicerContext) -> policy_pb2.StepResponse:
        t_recv = time.perf_counter()
        return await self._step(request, self.identity(context), t_recv)

    async def StreamSteps(
        self, request_iterator: AsyncIterator[policy_pb2.StepRequest], context: grpc.aio.ServicerContext
    ) -> None:
        """One response per request, in order; the first failure ends the stream with its status."""
        try:
            identity = self.identity(context)
        except Exception as exc:
            await self._fail(context, exc, "StreamSteps")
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
                    response = await self._step(request, identity, t_recv)
                except Exception as exc:
                    await self._fail(context, exc, "StreamSteps", request.episode_id)
                await context.write(response)
        finally:
            closing.cancel()

    @unary_rpc
    async def EndEpisode(
        self, request: policy_pb2.EndEpisodeRequest, context: grpc.aio.ServicerContext
    ) -> policy_pb2.EndEpisodeResponse:
        identity = self.identity(context)
        ep = self.store.get(request.episode_id, identity)
        async with ep.lock:  # let an in-flight step finish first
            if ep.closed:
                raise ServiceError(grpc.StatusCode.NOT_FOUND, f"episode {ep.episode_id} has ended")
            ep.closed = True
            self.store.remove(ep.episode_id)
        if self.snapshots is not None:
            self.snapshots.delete(ep.episode_id)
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

    @unary_rpc
    async def GetWorldState(
        self, request: policy_pb2.GetWorldStateRequest, context: grpc.aio.ServicerContext
    ) -> policy_pb2.WorldState:
        identity = self.identity(context)
        model = self._ready()
        ep = self.store.get(request.episode_id, identity)
        ep.busy += 1
        try:
            async with ep.lock:
                state = ep.state
                step = ep.next_step - 1
            wm = await self.batcher.call_aside(lambda p: p.world_map(state, 0))
        finally:
            ep.busy -= 1
            ep.last_seen = self.store.clock()
        return policy_pb2.WorldState(
            episode_id=ep.episode_id,
            voxel_size=float(wm["voxel_size"]),
            step_index=step,
            centers=numpy_to_tensor(np.asarray(wm["centers"], dtype=np.float32).reshape(-1, 3)),
            weights=numpy_to_tensor(np.asarray(wm["weights"], dtype=np.float32).reshape(-1)),
            last_seen=numpy_to_tensor(np.asarray(wm["last_seen"], dtype=np.int64).reshape(-1)),
            anchored=numpy_to_tensor(np.asarray(wm["anchored"]).astype(np.uint8).reshape(-1)),
            capacity=int(wm.get("capacity", model.world_capacity)),
            centroids=numpy_to_tensor(np.asarray(wm["centroids"], dtype=np.float32).reshape(-1, 3)),
        )

    # -- stepping ---------------------------------------------------------------------------------
    async def _step(self, req: policy_pb2.StepRequest, identity: str, t_recv: float) -> policy_pb2.StepResponse:
        """One step of an episode, under its lock. A call cancelled while the model runs (the client went away)
        still commits the step: the batcher's future is shielded and a background task commits it and only then
        frees the episode, so that a retry of the same step_index gets the stored answer."""
        model = self._ready()
        ep = self.store.get(req.episode_id, identity)
        ep.busy += 1
        try:
            await ep.lock.acquire()
        except BaseException:
            self._leave(ep, locked=False)
            raise
        handed_off = False
        try:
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
                if ep.resumed_at is not None and idx > ep.next_step:
                    hint += (
                        f"; the server restarted and resumed this episode from its snapshot at step_index "
                        f"{ep.resumed_at}: re-send the steps from {ep.next_step}"
                    )
                raise ServiceError(
                    grpc.StatusCode.FAILED_PRECONDITION,
                    f"step_index {idx} is out of order for episode {ep.episode_id}: {hint}",
                )
            check_message_size(req, self.settings.max_message_bytes)
            with self.batcher.expecting(ep.episode_id):
                obs = validate_step(req, ep.spec)
            t_valid = time.perf_counter()
            fut = self.batcher.submit(ep.state, obs, key=ep.episode_id, sample=not req.memory_only)
            try:
                res = await asyncio.shield(fut)
            except asyncio.CancelledError:
                handed_off = True
                task = asyncio.ensure_future(self._commit_orphan(fut, model, ep, idx, t_recv, t_valid))
                self._orphans.add(task)
                task.add_done_callback(self._orphan_done)
                raise
            return self._commit(model, ep, idx, res, t_recv, t_valid)
        finally:
            if not handed_off:
                self._leave(ep, locked=True)

    async def _commit_orphan(
        self,
        fut: asyncio.Future[InferenceResult],
        model: ServedModel,
        ep: LiveEpisode,
        idx: int,
        t_recv: float,
        t_valid: float,
    ) -> policy_pb2.StepResponse:
        """The rest of a step whose call was cancelled: commit it when the model is done, then free the episode."""
        try:
            return self._commit(model, ep, idx, await fut, t_recv, t_valid)
        finally:
            self._leave(ep, locked=True)

    def _leave(self, ep: LiveEpisode, locked: bool) -> None:
        if locked:
            ep.lock.release()
        ep.busy -= 1
        ep.last_seen = self.store.clock()

    def _orphan_done(self, task: asyncio.Task[policy_pb2.StepResponse]) -> None:
        self._orphans.discard(task)
        if task.cancelled():
            return
        exc = task.exception()
        if exc is not None and not isinstance(exc, ServiceError):
            log.error("step of a disconnected caller failed", exc_info=exc)

    def _commit(
        self,
        model: ServedModel,
        ep: LiveEpisode,
        idx: int,
        res: InferenceResult,
        t_recv: float,
        t_valid: float,
    ) -> policy_pb2.StepResponse:
        """Make step ``idx`` the episode's last committed step, count it, and return its response."""
        resp = self._response(model, ep, idx, res, t_recv, t_valid)
        ep.state = res.state
        ep.next_step = idx + 1
        ep.last_response = resp
        ep.world_tokens = res.world_tokens
        ep.latencies_ms.append(resp.timing.total_ms)
        self.store.touch_stats()  # occupancy gauges
        every = self.settings.snapshot_every_steps
        if self.snapshots is not None and every > 0 and ep.next_step % every == 0:
            self.snapshots.save(ep)
        m = self.metrics
        m.steps.inc()
        m.step_latency.observe(resp.timing.total_ms / 1000.0)
        m.step_queue.observe(res.queue_s)
        m.step_model.observe(res.model_s)
        m.step_preprocess.observe(t_valid - t_recv)
        return resp

    @staticmethod
    def _response(
        model: ServedModel, ep: LiveEpisode, idx: int, res: InferenceResult, t_recv: float, t_valid: float
    ) -> policy_pb2.StepResponse:
        """The StepResponse of ``res``: the action chunk (none for a memory-only step), timings, memory stats."""
        resp = policy_pb2.StepResponse(episode_id=ep.episode_id, step_index=idx)
        for i, row in enumerate(res.actions.tolist()):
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
        mem.world_capacity = model.world_capacity
        mem.world_anchored = res.world_anchored
        mem.ego_entries = res.ego_entries
        mem.ego_capacity = model.ego_capacity
        return resp
