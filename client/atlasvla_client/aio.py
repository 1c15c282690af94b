"""``grpc.aio`` client of the AtlasVLA ``PolicyService``: :class:`AsyncPolicyClient` and
:class:`AsyncStreamSession`, the coroutine counterparts of :class:`~atlasvla_client.client.PolicyClient`
and :class:`~atlasvla_client.client.StreamSession` (same arguments, requests, retries and results)."""

from __future__ import annotations

import asyncio
from time import perf_counter
from typing import Any, Dict, Optional

import grpc

from atlasvla_client._proto import policy_pb2, policy_pb2_grpc
from atlasvla_client.base import ClientBase, StreamErrors
from atlasvla_client.errors import PolicyError
from atlasvla_client.requests import step_input
from atlasvla_client.results import (
    Episode,
    EpisodeSummary,
    StepResult,
    decode_world_state,
    parse_end_response,
    parse_step_response,
)

__all__ = ["AsyncPolicyClient", "AsyncStreamSession"]


class AsyncPolicyClient(ClientBase):
    """``grpc.aio`` client with the same methods as :class:`~atlasvla_client.client.PolicyClient` (coroutines).

    The channel is created lazily inside the running event loop on the first call. Use
    ``async with`` or ``await client.close()``.
    """

    def __init__(self, target: str, **kwargs: Any) -> None:
        super().__init__(target, **kwargs)
        self._channel: Any = None
        self._stub: Any = None

    def _ensure(self) -> Any:
        if self._stub is None:
            if self._credentials is not None:
                self._channel = grpc.aio.secure_channel(self.target, self._credentials, options=self._options)
            else:
                self._channel = grpc.aio.insecure_channel(self.target, options=self._options)
            self._stub = policy_pb2_grpc.PolicyServiceStub(self._channel)
        return self._stub

    async def _unary(self, method: str, request: Any) -> Any:
        fn = getattr(self._ensure(), method)
        return await self.retry.call_async(
            lambda: fn(request, timeout=self.timeout_s, metadata=self.request_metadata(request)), method, self.timeout_s
        )

    async def server_info(self) -> policy_pb2.ServerInfo:
        """``GetServerInfo``."""
        return await self._unary("GetServerInfo", policy_pb2.GetServerInfoRequest())

    async def start_episode(
        self, instruction: str, intrinsics: Any, hand_to_camera: Any, robot_id: str = "", seed: int = 0
    ) -> Episode:
        """``StartEpisode``; returns an :class:`Episode` whose methods return awaitables."""
        if self.resize_to_model and self._model_size is None:
            self._learn_model_size(await self.server_info())
        req, camera = self._start_request(instruction, intrinsics, hand_to_camera, robot_id, seed)
        resp = await self._unary("StartEpisode", req)
        self._started(resp, req, camera)
        return Episode(resp.episode_id, resp.server, resp.idle_timeout_s, self, resp)

    async def step(self, episode_id: str, *args: Any, **kwargs: Any) -> StepResult:
        """Unary ``Step``; arguments as :meth:`PolicyClient.step <atlasvla_client.client.PolicyClient.step>`."""
        return await self.step_request(self.requests.step(episode_id, step_input(*args, **kwargs)))

    async def observe(self, episode_id: str, *args: Any, **kwargs: Any) -> StepResult:
        """Unary memory-only ``Step`` (arguments as :meth:`step`): the result has no actions."""
        req = self.requests.step(episode_id, step_input(*args, **kwargs), memory_only=True)
        return await self.step_request(req)

    async def step_request(self, request: policy_pb2.StepRequest) -> StepResult:
        """Send a prebuilt ``StepRequest``."""
        t0 = perf_counter()
        resp = await self._unary("Step", request)
        return parse_step_response(resp, round_trip_ms=(perf_counter() - t0) * 1e3)

    def stream(self, episode_id: str, *, stream_timeout_s: Optional[float] = None) -> AsyncStreamSession:
        """An :class:`AsyncStreamSession` (opened lazily; use ``async with``)."""
        return AsyncStreamSession(self, episode_id, stream_timeout_s=stream_timeout_s)

    async def end_episode(self, episode_id: str, success: Optional[bool] = None) -> EpisodeSummary:
        """``EndEpisode``."""
        resp = await self._unary("EndEpisode", self.requests.end_episode(episode_id, success))
        self._forget_route(episode_id)
        return parse_end_response(resp)

    async def world_state(self, episode_id: str) -> Dict[str, Any]:
        """``GetWorldState`` decoded by :func:`~atlasvla_client.results.decode_world_state`."""
        ws = await self._unary("GetWorldState", policy_pb2.GetWorldStateRequest(episode_id=episode_id))
        return decode_world_state(ws)

    async def close(self) -> None:
        """Close the channel (idempotent)."""
        if self._channel is not None:
            channel, self._channel, self._stub = self._channel, None, None
            await channel.close()

    async def __aenter__(self) -> AsyncPolicyClient:
        return self

    async def __aexit__(self, *exc: Any) -> None:
        await self.close()


class AsyncStreamSession:
    """Async ``StreamSteps`` session; same semantics as :class:`~atlasvla_client.client.StreamSession`."""

    def __init__(self, client: AsyncPolicyClient, episode_id: str, *, stream_timeout_s: Optional[float] = None) -> None:
        self._client = client
        self.episode_id = episode_id
        self._stream_timeout_s = stream_timeout_s
        self._call: Any = None
        self._closed = False

    def _teardown(self) -> None:
        call, self._call = self._call, None
        if call is not None:
            call.cancel()

    async def step(self, *args: Any, **kwargs: Any) -> StepResult:
        """Send one :class:`~atlasvla_client.requests.StepInput` (or its fields) and await its response."""
        return await self.step_request(self._client.requests.step(self.episode_id, step_input(*args, **kwargs)))

    async def observe(self, *args: Any, **kwargs: Any) -> StepResult:
        """A memory-only step on the stream (arguments as :meth:`step`): the result has no actions."""
        req = self._client.requests.step(self.episode_id, step_input(*args, **kwargs), memory_only=True)
        return await self.step_request(req)

    async def _write_read(self, request: policy_pb2.StepRequest) -> Any:
        await self._call.write(request)
        resp = await self._call.read()
        if resp is grpc.aio.EOF:
            code = await self._call.code()
            details = await self._call.details()
            raise PolicyError(code, details or "server closed the stream without answering", StreamErrors.METHOD)
        return resp

    async def _exchange(self, request: policy_pb2.StepRequest) -> policy_pb2.StepResponse:
        """One attempt: (re)open the stream if needed, send, await the answer within ``timeout_s``."""
        if self._call is None:
            self._call = self._client._ensure().StreamSteps(
                timeout=self._stream_timeout_s, metadata=self._client.call_metadata(self.episode_id)
            )
        try:
            resp = await asyncio.wait_for(self._write_read(request), timeout=self._client.timeout_s)
        except asyncio.TimeoutError:
            self._teardown()
            raise StreamErrors.no_answer(request, self._client.timeout_s) from None
        except (grpc.RpcError, PolicyError):
            self._teardown()
            raise
        except asyncio.InvalidStateError as exc:
            self._teardown()
            raise PolicyError(grpc.StatusCode.UNKNOWN, f"stream already finished: {exc}", StreamErrors.METHOD) from exc
        mismatch = StreamErrors.mismatch(request, resp)
        if mismatch is not None:
            self._teardown()
            raise mismatch
        return resp

    async def step_request(self, request: policy_pb2.StepRequest) -> StepResult:
        """Send a prebuilt ``StepRequest`` on the stream."""
        if self._closed:
            raise StreamErrors.closed()
        t0 = perf_counter()
        resp = await self._client.retry.call_async(lambda: self._exchange(request), StreamErrors.METHOD)
        return parse_step_response(resp, round_trip_ms=(perf_counter() - t0) * 1e3)

    async def close(self) -> None:
        """Half-close the stream and wait up to ``timeout_s`` for the server to finish (idempotent)."""
        if self._closed:
            return
        self._closed = True
        call, self._call = self._call, None
        if call is None:
            return
        try:
            await asyncio.wait_for(call.done_writing(), timeout=self._client.timeout_s)
            while True:
                r = await asyncio.wait_for(call.read(), timeout=self._client.timeout_s)
                if r is grpc.aio.EOF:
                    break
        except (asyncio.TimeoutError, grpc.RpcError, asyncio.InvalidStateError):
            call.cancel()  # the session is going away; the status is irrelevant to the caller

    async def __aenter__(self) -> AsyncStreamSession:
        return self

    async def __aexit__(self, *exc: Any) -> None:
        await self.close()
