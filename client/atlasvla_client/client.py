"""gRPC clients for the AtlasVLA ``PolicyService``: :class:`PolicyClient` (sync, here) and
:class:`~atlasvla_client.aio.AsyncPolicyClient` (``grpc.aio``, re-exported here).

Conventions (see ``proto/atlasvla/v1/policy.proto``): poses are 4x4 rigid transforms in the robot
base frame, metres; images are RGB ``uint8 [H, W, 3]`` of the episode's intrinsics size; depth is
float32 metres or uint16 millimetres ``[H, W]``; ``step_index`` counts environment steps from 0.

A step is a :class:`~atlasvla_client.requests.StepInput`; every step method also takes its fields
directly, ``step(t, rgb, ee_pose=T, gripper=g, depth=d)``. ``observe`` sends the same frame as a
memory-only step: the server updates the episode's memory and answers without actions.

Every RPC carries a deadline (``timeout_s``; for streams, per step). Calls failing with
``UNAVAILABLE`` are retried with exponential backoff (``retries`` times); a retried ``Step`` with
the same ``step_index`` is safe because the server replays its stored answer. Any other failure
raises :class:`~atlasvla_client.errors.PolicyError` with the gRPC status code and server message.
"""

from __future__ import annotations

import queue
import threading
import time
from typing import Any, Dict, Optional

import grpc

from atlasvla_client._proto import policy_pb2, policy_pb2_grpc
from atlasvla_client.aio import AsyncPolicyClient, AsyncStreamSession
from atlasvla_client.base import DEFAULT_MAX_MESSAGE_BYTES, ClientBase, StreamErrors
from atlasvla_client.errors import PolicyError
from atlasvla_client.requests import StepInput, step_input
from atlasvla_client.results import (
    Episode,
    EpisodeSummary,
    StepResult,
    decode_world_state,
    parse_end_response,
    parse_step_response,
)

__all__ = [
    "PolicyClient",
    "AsyncPolicyClient",
    "StreamSession",
    "AsyncStreamSession",
    "Episode",
    "StepInput",
    "StepResult",
    "EpisodeSummary",
    "parse_step_response",
    "decode_world_state",
    "DEFAULT_MAX_MESSAGE_BYTES",
]


class PolicyClient(ClientBase):
    """Synchronous client of ``atlasvla.v1.PolicyService``; thread-safe for unary calls.

    Use as a context manager or call :meth:`close`. See :class:`~atlasvla_client.base.ClientBase`
    for the arguments.
    """

    def __init__(self, target: str, **kwargs: Any) -> None:
        super().__init__(target, **kwargs)
        if self._credentials is not None:
            self._channel = grpc.secure_channel(target, self._credentials, options=self._options)
        else:
            self._channel = grpc.insecure_channel(target, options=self._options)
        self._stub = policy_pb2_grpc.PolicyServiceStub(self._channel)
        self._closed = False

    def _unary(self, method: str, request: Any) -> Any:
        fn = getattr(self._stub, method)
        return self.retry.call(
            lambda: fn(request, timeout=self.timeout_s, metadata=self.request_metadata(request)), method, self.timeout_s
        )

    def server_info(self) -> policy_pb2.ServerInfo:
        """``GetServerInfo``: model, action space, limits."""
        return self._unary("GetServerInfo", policy_pb2.GetServerInfoRequest())

    def start_episode(
        self, instruction: str, intrinsics: Any, hand_to_camera: Any, robot_id: str = "", seed: int = 0
    ) -> Episode:
        """``StartEpisode``; arguments as :meth:`RequestBuilder.start_episode
        <atlasvla_client.requests.RequestBuilder.start_episode>`. Returns an :class:`Episode`."""
        if self.resize_to_model and self._model_size is None:
            self._learn_model_size(self.server_info())
        req, camera = self._start_request(instruction, intrinsics, hand_to_camera, robot_id, seed)
        resp = self._unary("StartEpisode", req)
        self._started(resp, req, camera)
        return Episode(resp.episode_id, resp.server, resp.idle_timeout_s, self, resp)

    def step(self, episode_id: str, *args: Any, **kwargs: Any) -> StepResult:
        """Unary ``Step`` of a :class:`StepInput` (or its fields). Retries on UNAVAILABLE are replay-safe."""
        return self.step_request(self.requests.step(episode_id, step_input(*args, **kwargs)))

    def observe(self, episode_id: str, *args: Any, **kwargs: Any) -> StepResult:
        """Unary memory-only ``Step`` (arguments as :meth:`step`): the result has no actions."""
        return self.step_request(self.requests.step(episode_id, step_input(*args, **kwargs), memory_only=True))

    def step_request(self, request: policy_pb2.StepRequest) -> StepResult:
        """Send a prebuilt ``StepRequest``."""
        t0 = time.perf_counter()
        resp = self._unary("Step", request)
        return parse_step_response(resp, round_trip_ms=(time.perf_counter() - t0) * 1e3)

    def stream(self, episode_id: str, *, stream_timeout_s: Optional[float] = None) -> StreamSession:
        """Open a ``StreamSteps`` session for ``episode_id`` (one request, one response, in order).
        ``stream_timeout_s`` bounds the whole stream (default: none; each step has ``timeout_s``)."""
        return StreamSession(self, episode_id, stream_timeout_s=stream_timeout_s)

    def end_episode(self, episode_id: str, success: Optional[bool] = None) -> EpisodeSummary:
        """``EndEpisode``; ``success`` is the controller's judgement if known."""
        resp = self._unary("EndEpisode", self.requests.end_episode(episode_id, success))
        self._forget_route(episode_id)
        return parse_end_response(resp)

    def world_state(self, episode_id: str) -> Dict[str, Any]:
        """``GetWorldState`` decoded by :func:`decode_world_state`."""
        return decode_world_state(self._unary("GetWorldState", policy_pb2.GetWorldStateRequest(episode_id=episode_id)))

    def close(self) -> None:
        """Close the channel (idempotent)."""
        if not self._closed:
            self._closed = True
            self._channel.close()

    def __enter__(self) -> PolicyClient:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


_END = object()  # request-iterator sentinel (half-close)
_EOF = object()  # response-reader sentinel (server closed OK)


class StreamSession:
    """A ``StreamSteps`` bidirectional stream bound to one episode (sync).

    :meth:`step` sends one request and waits at most ``timeout_s`` for its response. After any
    failure the stream is torn down and the next :meth:`step` opens a new one; on ``UNAVAILABLE``
    the same request is re-sent on a fresh stream (up to ``retries`` times; the server replays an
    already-processed ``step_index``). Not thread-safe: one caller at a time.
    """

    def __init__(self, client: PolicyClient, episode_id: str, *, stream_timeout_s: Optional[float] = None) -> None:
        self._client = client
        self.episode_id = episode_id
        self._stream_timeout_s = stream_timeout_s
        self._call: Any = None
        self._requests: queue.Queue[Any] = queue.Queue()
        self._responses: queue.Queue[Any] = queue.Queue()
        self._reader: Optional[threading.Thread] = None
        self._closed = False

    def _open(self) -> None:
        requests: queue.Queue[Any] = queue.Queue()
        responses: queue.Queue[Any] = queue.Queue()
        call = self._client._stub.StreamSteps(
            iter(requests.get, _END),
            timeout=self._stream_timeout_s,
            metadata=self._client.call_metadata(self.episode_id),
        )
        reader = threading.Thread(target=self._read, args=(call, responses), name="atlasvla-stream-reader", daemon=True)
        reader.start()
        self._requests, self._responses, self._call, self._reader = requests, responses, call, reader

    @staticmethod
    def _read(call: Any, out: queue.Queue[Any]) -> None:
        try:
            for resp in call:
                out.put(resp)
        except grpc.RpcError as exc:
            out.put(exc)
            return
        out.put(_EOF)

    def _teardown(self) -> None:
        call, self._call = self._call, None
        if call is not None:
            self._requests.put(_END)
            call.cancel()
        if self._reader is not None:
            self._reader.join(timeout=1.0)
            self._reader = None

    def step(self, *args: Any, **kwargs: Any) -> StepResult:
        """Send one :class:`StepInput` (or its fields) on the stream and wait for its response."""
        return self.step_request(self._client.requests.step(self.episode_id, step_input(*args, **kwargs)))

    def observe(self, *args: Any, **kwargs: Any) -> StepResult:
        """A memory-only step on the stream (arguments as :meth:`step`): the result has no actions."""
        req = self._client.requests.step(self.episode_id, step_input(*args, **kwargs), memory_only=True)
        return self.step_request(req)

    def _exchange(self, request: policy_pb2.StepRequest) -> policy_pb2.StepResponse:
        """One attempt: (re)open the stream if needed, send, wait for the answer."""
        if self._call is None:
            self._open()
        self._requests.put(request)
        try:
            item = self._responses.get(timeout=self._client.timeout_s)
        except queue.Empty:
            self._teardown()
            raise StreamErrors.no_answer(request, self._client.timeout_s) from None
        if isinstance(item, policy_pb2.StepResponse):
            mismatch = StreamErrors.mismatch(request, item)
            if mismatch is not None:
                self._teardown()
                raise mismatch
            return item
        self._teardown()
        if item is _EOF:
            raise PolicyError(
                grpc.StatusCode.UNKNOWN, "server closed the stream without answering", StreamErrors.METHOD
            )
        assert isinstance(item, grpc.RpcError)
        raise item

    def step_request(self, request: policy_pb2.StepRequest) -> StepResult:
        """Send a prebuilt ``StepRequest`` on the stream."""
        if self._closed:
            raise StreamErrors.closed()
        t0 = time.perf_counter()
        resp = self._client.retry.call(lambda: self._exchange(request), StreamErrors.METHOD)
        return parse_step_response(resp, round_trip_ms=(time.perf_counter() - t0) * 1e3)

    def close(self) -> None:
        """Half-close the stream and wait briefly for the server to finish (idempotent)."""
        if self._closed:
            return
        self._closed = True
        if self._call is not None:
            self._requests.put(_END)
            if self._reader is not None:
                self._reader.join(timeout=self._client.timeout_s)
                if self._reader.is_alive():
                    self._call.cancel()
                    self._reader.join(timeout=1.0)
            self._call = None
            self._reader = None

    def __enter__(self) -> StreamSession:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()
