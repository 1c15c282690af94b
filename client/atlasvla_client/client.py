"""gRPC clients for the AtlasVLA ``PolicyService``: :class:`PolicyClient` (sync) and
:class:`AsyncPolicyClient` (``grpc.aio``).

Conventions (see ``proto/atlasvla/v1/policy.proto``): poses are 4x4 rigid transforms in the robot
base frame, metres; images are RGB ``uint8 [H, W, 3]`` of the episode's intrinsics size; depth is
float32 metres or uint16 millimetres ``[H, W]``; ``step_index`` counts environment steps from 0.

Every RPC carries a deadline (``timeout_s``; for streams, per step). Calls failing with
``UNAVAILABLE`` are retried with exponential backoff (``retries`` times); a retried ``Step`` with
the same ``step_index`` is safe because the server replays its stored answer. Any other failure
raises :class:`~atlasvla_client.errors.PolicyError` with the gRPC status code and server message.
"""

from __future__ import annotations

import asyncio
import math
import os
import queue
import random
import threading
import time
from dataclasses import dataclass
from dataclasses import field as dc_field
from typing import Any, Dict, List, Optional, Sequence, Tuple, Union

import grpc
import numpy as np

from atlasvla_client._proto import policy_pb2, policy_pb2_grpc
from atlasvla_client.contract import check_proprio, intrinsics_to_proto
from atlasvla_client.errors import ContractError, PolicyError
from atlasvla_client.images import ENCODINGS, encode_image
from atlasvla_client.tensors import DEFAULT_RIGID_TOL, check_rigid, matrix_to_proto, numpy_to_tensor, tensor_to_numpy

__all__ = [
    "PolicyClient",
    "AsyncPolicyClient",
    "StreamSession",
    "AsyncStreamSession",
    "Episode",
    "StepResult",
    "EpisodeSummary",
    "parse_step_response",
    "decode_world_state",
    "DEFAULT_MAX_MESSAGE_BYTES",
]

#: Default send / receive limit, bytes (a 224x224 raw frame plus depth is ~250 KB).
DEFAULT_MAX_MESSAGE_BYTES = 32 * 1024 * 1024
_USER_AGENT = "atlasvla-client/0.1.0"

PathOrBytes = Union[str, "os.PathLike[str]", bytes]


# ------------------------------------------------------------------------------------------------
# Result types
# ------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class StepResult:
    """One decoded ``StepResponse``.

    Attributes:
        episode_id: the episode.
        step_index: the environment step of the request.
        actions: float32 ``[N, D]`` (N = chunk length, D = action dims in
            ``ServerInfo.action_space.dimension_names`` order; gripper exactly 0 or 1).
        action_steps: int64 ``[N]``, the environment step each action is for
            (``step_index .. step_index + N - 1``).
        timing: server timing, ``queue_ms, preprocess_ms, model_ms, total_ms`` (milliseconds) and
            ``batch_size``.
        memory: ``world_tokens, world_capacity, world_anchored, ego_entries, ego_capacity``.
        replayed: the server replayed its stored answer to a retried ``step_index``.
        round_trip_ms: client-measured wall time of the call including retries, milliseconds
            (NaN when decoded outside a call).
        raw: the response message.
    """

    episode_id: str
    step_index: int
    actions: np.ndarray
    action_steps: np.ndarray
    timing: Dict[str, float]
    memory: Dict[str, int]
    replayed: bool
    round_trip_ms: float
    raw: policy_pb2.StepResponse = dc_field(repr=False)


@dataclass(frozen=True)
class EpisodeSummary:
    """A decoded ``EndEpisodeResponse``: steps taken, wall duration (s), server-side step latency
    percentiles (``p50_ms, p90_ms, p99_ms, mean_ms, max_ms``) and the reported success (or None)."""

    episode_id: str
    steps: int
    duration_s: float
    latency: Dict[str, float]
    success: Optional[bool]
    raw: policy_pb2.EndEpisodeResponse = dc_field(repr=False)


@dataclass(frozen=True)
class Episode:
    """Handle of a started episode. The methods delegate to the client that started it (for an
    :class:`AsyncPolicyClient` they return awaitables)."""

    episode_id: str
    server: policy_pb2.ServerInfo = dc_field(repr=False)
    idle_timeout_s: float
    client: Any = dc_field(repr=False, compare=False)
    raw: policy_pb2.StartEpisodeResponse = dc_field(repr=False, compare=False)

    def step(self, step_index: int, rgb: Any, **kwargs: Any) -> Any:
        """``client.step(self.episode_id, step_index, rgb, ...)``."""
        return self.client.step(self.episode_id, step_index, rgb, **kwargs)

    def stream(self) -> Any:
        """``client.stream(self.episode_id)``."""
        return self.client.stream(self.episode_id)

    def end(self, success: Optional[bool] = None) -> Any:
        """``client.end_episode(self.episode_id, success)``."""
        return self.client.end_episode(self.episode_id, success)

    def world_state(self) -> Any:
        """``client.world_state(self.episode_id)``."""
        return self.client.world_state(self.episode_id)


def parse_step_response(
    resp: policy_pb2.StepResponse, *, round_trip_ms: float = float("nan"), strict: bool = True
) -> StepResult:
    """Decode a ``StepResponse``; with ``strict`` check that every action has the same number of
    values and that ``actions[i].step_index == step_index + i`` (``ContractError`` otherwise)."""
    n = len(resp.actions)
    dims = len(resp.actions[0].values) if n else 0
    steps = np.fromiter((a.step_index for a in resp.actions), dtype=np.int64, count=n)
    if strict:
        for i, a in enumerate(resp.actions):
            if len(a.values) != dims:
                raise ContractError(f"actions[{i}].values", f"has {len(a.values)} values, actions[0] has {dims}")
        expected = resp.step_index + np.arange(n, dtype=np.int64)
        bad = np.nonzero(steps != expected)[0]
        if bad.size:
            i = int(bad[0])
            raise ContractError(f"actions[{i}].step_index", f"is {int(steps[i])}, expected {int(expected[i])}")
    actions = np.array([list(a.values) for a in resp.actions], dtype=np.float32).reshape(n, dims)
    t = resp.timing
    m = resp.memory
    return StepResult(
        episode_id=resp.episode_id,
        step_index=int(resp.step_index),
        actions=actions,
        action_steps=steps,
        timing={
            "queue_ms": t.queue_ms,
            "preprocess_ms": t.preprocess_ms,
            "model_ms": t.model_ms,
            "total_ms": t.total_ms,
            "batch_size": int(t.batch_size),
        },
        memory={
            "world_tokens": int(m.world_tokens),
            "world_capacity": int(m.world_capacity),
            "world_anchored": int(m.world_anchored),
            "ego_entries": int(m.ego_entries),
            "ego_capacity": int(m.ego_capacity),
        },
        replayed=bool(resp.replayed),
        round_trip_ms=round_trip_ms,
        raw=resp,
    )


def _parse_end(resp: policy_pb2.EndEpisodeResponse) -> EpisodeSummary:
    lat = resp.latency
    return EpisodeSummary(
        episode_id=resp.episode_id,
        steps=int(resp.steps),
        duration_s=resp.duration_s,
        latency={
            "p50_ms": lat.p50_ms,
            "p90_ms": lat.p90_ms,
            "p99_ms": lat.p99_ms,
            "mean_ms": lat.mean_ms,
            "max_ms": lat.max_ms,
        },
        success=resp.success if resp.HasField("success") else None,
        raw=resp,
    )


def decode_world_state(ws: policy_pb2.WorldState) -> Dict[str, Any]:
    """Decode a ``WorldState`` into a dict of numpy arrays (all metres, base frame).

    Keys: ``episode_id, voxel_size (m), step_index, capacity``, ``centers`` float32 [M, 3],
    ``weights`` float32 [M], ``last_seen`` int64 [M], ``anchored`` uint8 [M], ``centroids``
    float32 [M, 3] (``None`` if the server did not send it). Raises ``ContractError`` on malformed
    or inconsistent tensors.
    """
    centers = tensor_to_numpy(
        ws.centers, field="centers", allowed_dtypes=("DTYPE_FLOAT32",), shape=(None, 3), copy=True
    )
    m = centers.shape[0]
    out: Dict[str, Any] = {
        "episode_id": ws.episode_id,
        "voxel_size": ws.voxel_size,
        "step_index": int(ws.step_index),
        "capacity": int(ws.capacity),
        "centers": centers,
        "weights": tensor_to_numpy(
            ws.weights, field="weights", allowed_dtypes=("DTYPE_FLOAT32",), shape=(m,), copy=True
        ),
        "last_seen": tensor_to_numpy(
            ws.last_seen, field="last_seen", allowed_dtypes=("DTYPE_INT64",), shape=(m,), copy=True
        ),
        "anchored": tensor_to_numpy(
            ws.anchored, field="anchored", allowed_dtypes=("DTYPE_UINT8",), shape=(m,), copy=True
        ),
        "centroids": None,
    }
    if ws.HasField("centroids"):
        out["centroids"] = tensor_to_numpy(
            ws.centroids, field="centroids", allowed_dtypes=("DTYPE_FLOAT32",), shape=(m, 3), copy=True
        )
    return out


# ------------------------------------------------------------------------------------------------
# Shared configuration and request building
# ------------------------------------------------------------------------------------------------


def _read_pem(value: Optional[PathOrBytes], what: str) -> Optional[bytes]:
    if value is None:
        return None
    if isinstance(value, (bytes, bytearray)):
        return bytes(value)
    path = os.fspath(value)
    try:
        with open(path, "rb") as fh:
            return fh.read()
    except OSError as exc:
        raise ValueError(f"cannot read {what} from {path!r}: {exc}") from exc


def _rpc_error(exc: grpc.RpcError, method: str) -> PolicyError:
    code = exc.code() if hasattr(exc, "code") else None
    details = exc.details() if hasattr(exc, "details") else None
    return PolicyError(code, details or str(exc), method, cause=exc)


class _ClientBase:
    """Configuration, channel credentials and request building shared by both clients."""

    def __init__(
        self,
        target: str,
        *,
        token: Optional[str] = None,
        tls_root_cert: Optional[PathOrBytes] = None,
        tls_client_cert: Optional[PathOrBytes] = None,
        tls_client_key: Optional[PathOrBytes] = None,
        tls: Optional[bool] = None,
        server_name_override: Optional[str] = None,
        timeout_s: float = 10.0,
        retries: int = 3,
        backoff_initial_s: float = 0.05,
        backoff_max_s: float = 2.0,
        jpeg_quality: int = 90,
        image_encoding: str = "jpeg",
        max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES,
        validate: bool = True,
        rigid_tol: float = DEFAULT_RIGID_TOL,
    ) -> None:
        """
        Args:
            target: ``host:port`` (any gRPC target string).
            token: bearer token, sent as metadata ``authorization: Bearer <token>`` on every call.
            tls_root_cert: PEM bytes, or a path to them, of the CA that signed the server cert.
                Giving any TLS argument (or ``tls=True``) makes the channel TLS; with ``tls=True``
                and no root cert the system roots are used.
            tls_client_cert, tls_client_key: PEM bytes or paths, for mutual TLS (both or neither).
            tls: force TLS on (True) or off (False); default: on iff a TLS file is given.
            server_name_override: TLS name to verify instead of the target host (tests, IPs).
            timeout_s: deadline of each call attempt (for streams: of each step), seconds.
            retries: extra attempts on ``UNAVAILABLE`` (0 disables retrying).
            backoff_initial_s, backoff_max_s: exponential backoff between attempts, seconds
                (doubled per attempt, capped, with 50-100 % jitter).
            jpeg_quality: 1..100, for ``image_encoding="jpeg"``.
            image_encoding: how numpy frames are sent: ``"jpeg"``, ``"png"`` or ``"raw"``.
            max_message_bytes: channel send / receive limit, bytes.
            validate: check poses / gripper / intrinsics client-side before sending (fail fast).
            rigid_tol: tolerance of the client-side pose rigidity check (see ``check_rigid``).
        """
        if image_encoding not in ENCODINGS:
            raise ValueError(f"image_encoding must be one of {ENCODINGS}, got {image_encoding!r}")
        if not 1 <= int(jpeg_quality) <= 100:
            raise ValueError(f"jpeg_quality must be in 1..100, got {jpeg_quality}")
        if not (timeout_s > 0 and math.isfinite(timeout_s)):
            raise ValueError(f"timeout_s must be finite and > 0, got {timeout_s}")
        if retries < 0:
            raise ValueError(f"retries must be >= 0, got {retries}")
        if (tls_client_cert is None) != (tls_client_key is None):
            raise ValueError("mutual TLS needs both tls_client_cert and tls_client_key")
        if token is not None and (not token or any(c in token for c in "\r\n")):
            raise ValueError("token must be a non-empty single-line string")
        self.target = target
        self.timeout_s = float(timeout_s)
        self.retries = int(retries)
        self.backoff_initial_s = float(backoff_initial_s)
        self.backoff_max_s = float(backoff_max_s)
        self.jpeg_quality = int(jpeg_quality)
        self.image_encoding = image_encoding
        self.max_message_bytes = int(max_message_bytes)
        self.validate = bool(validate)
        self.rigid_tol = float(rigid_tol)
        self._metadata: Tuple[Tuple[str, str], ...] = (("authorization", f"Bearer {token}"),) if token else ()
        root = _read_pem(tls_root_cert, "tls_root_cert")
        cert = _read_pem(tls_client_cert, "tls_client_cert")
        key = _read_pem(tls_client_key, "tls_client_key")
        use_tls = tls if tls is not None else any(v is not None for v in (root, cert, key))
        if not use_tls and any(v is not None for v in (root, cert, key)):
            raise ValueError("TLS files given but tls=False")
        self._credentials: Optional[grpc.ChannelCredentials] = (
            grpc.ssl_channel_credentials(root_certificates=root, private_key=key, certificate_chain=cert)
            if use_tls
            else None
        )
        opts: List[Tuple[str, Any]] = [
            ("grpc.max_send_message_length", self.max_message_bytes),
            ("grpc.max_receive_message_length", self.max_message_bytes),
            ("grpc.primary_user_agent", _USER_AGENT),
        ]
        if server_name_override:
            opts.append(("grpc.ssl_target_name_override", server_name_override))
        self._options = tuple(opts)

    # -- helpers ---------------------------------------------------------------------------------

    def _backoff(self, attempt: int) -> float:
        base = min(self.backoff_max_s, self.backoff_initial_s * (2.0**attempt))
        return base * random.uniform(0.5, 1.0)

    def build_start_request(
        self,
        instruction: str,
        intrinsics: Any,
        hand_to_camera: Any,
        robot_id: str = "",
        seed: int = 0,
    ) -> policy_pb2.StartEpisodeRequest:
        """Build a ``StartEpisodeRequest``; ``intrinsics`` is a mapping / object with
        ``fx, fy, cx, cy`` (pixels) and ``width, height`` (pixels) or an ``Intrinsics`` message;
        ``hand_to_camera`` is the camera pose in the end-effector frame, rigid 4x4, metres."""
        req = policy_pb2.StartEpisodeRequest(instruction=instruction, robot_id=robot_id, seed=int(seed))
        intrinsics_to_proto(intrinsics, out=req.intrinsics)
        if self.validate:
            check_rigid(hand_to_camera, field="hand_to_camera", tol=self.rigid_tol)
        matrix_to_proto(hand_to_camera, out=req.hand_to_camera)
        return req

    def build_step_request(
        self,
        episode_id: str,
        step_index: int,
        rgb: Any,
        *,
        ee_pose: Any,
        gripper: float,
        depth: Any = None,
        joint_positions: Sequence[float] = (),
        timestamp: Optional[float] = None,
    ) -> policy_pb2.StepRequest:
        """Build a ``StepRequest``.

        Args:
            rgb: RGB ``uint8 [H, W, 3]`` array (encoded with the client's ``image_encoding``) or a
                ready ``Image`` message.
            ee_pose: end-effector pose in the base frame, rigid 4x4, metres.
            gripper: opening in [0, 1], 0 = fully open, 1 = fully closed.
            depth: optional ``[H, W]`` float metres (sent as float32) or uint16 millimetres, or a
                ``Tensor`` message; 0 marks missing readings.
            joint_positions: arm joint angles, radians (informational).
            timestamp: capture time, seconds since the Unix epoch; default ``time.time()``.
        """
        req = policy_pb2.StepRequest(
            episode_id=episode_id,
            step_index=int(step_index),
            timestamp=time.time() if timestamp is None else float(timestamp),
        )
        if isinstance(rgb, policy_pb2.Image):
            req.wrist_rgb.CopyFrom(rgb)
        else:
            encode_image(rgb, self.image_encoding, quality=self.jpeg_quality, out=req.wrist_rgb)
        if depth is not None:
            if isinstance(depth, policy_pb2.Tensor):
                req.depth.CopyFrom(depth)
            else:
                d = np.asarray(depth)
                if d.ndim != 2:
                    raise ContractError("depth", f"expected shape [H, W], got {list(d.shape)}")
                if d.dtype != np.uint16:
                    if d.dtype.kind not in "fiu":
                        raise ContractError("depth", f"expected float metres or uint16 millimetres, got {d.dtype}")
                    d = d.astype(np.float32, copy=False)
                numpy_to_tensor(d, out=req.depth)
        matrix_to_proto(ee_pose, out=req.proprio.ee_pose)
        req.proprio.gripper = float(gripper)
        req.proprio.joint_positions.extend(float(q) for q in joint_positions)
        if self.validate:
            check_proprio(req.proprio, tol=self.rigid_tol)
        return req


# ------------------------------------------------------------------------------------------------
# Sync client
# ------------------------------------------------------------------------------------------------


class PolicyClient(_ClientBase):
    """Synchronous client of ``atlasvla.v1.PolicyService``; thread-safe for unary calls.

    Use as a context manager or call :meth:`close`. See :class:`_ClientBase` for the arguments.
    """

    def __init__(self, target: str, **kwargs: Any) -> None:
        super().__init__(target, **kwargs)
        if self._credentials is not None:
            self._channel = grpc.secure_channel(target, self._credentials, options=self._options)
        else:
            self._channel = grpc.insecure_channel(target, options=self._options)
        self._stub = policy_pb2_grpc.PolicyServiceStub(self._channel)
        self._closed = False

    # -- plumbing --------------------------------------------------------------------------------

    def _unary(self, method: str, request: Any) -> Any:
        fn = getattr(self._stub, method)
        attempt = 0
        while True:
            try:
                return fn(request, timeout=self.timeout_s, metadata=self._metadata)
            except grpc.RpcError as exc:
                if exc.code() == grpc.StatusCode.UNAVAILABLE and attempt < self.retries:
                    time.sleep(self._backoff(attempt))
                    attempt += 1
                    continue
                raise _rpc_error(exc, method) from exc

    # -- API -------------------------------------------------------------------------------------

    def server_info(self) -> policy_pb2.ServerInfo:
        """``GetServerInfo``: model, action space, limits."""
        return self._unary("GetServerInfo", policy_pb2.GetServerInfoRequest())

    def start_episode(
        self,
        instruction: str,
        intrinsics: Any,
        hand_to_camera: Any,
        robot_id: str = "",
        seed: int = 0,
    ) -> Episode:
        """``StartEpisode``; see :meth:`build_start_request` for the arguments. Returns an :class:`Episode`."""
        req = self.build_start_request(instruction, intrinsics, hand_to_camera, robot_id, seed)
        resp = self._unary("StartEpisode", req)
        return Episode(resp.episode_id, resp.server, resp.idle_timeout_s, self, resp)

    def step(
        self,
        episode_id: str,
        step_index: int,
        rgb: Any,
        *,
        ee_pose: Any,
        gripper: float,
        depth: Any = None,
        joint_positions: Sequence[float] = (),
        timestamp: Optional[float] = None,
    ) -> StepResult:
        """Unary ``Step``; see :meth:`build_step_request`. Retries on UNAVAILABLE are replay-safe."""
        req = self.build_step_request(
            episode_id,
            step_index,
            rgb,
            ee_pose=ee_pose,
            gripper=gripper,
            depth=depth,
            joint_positions=joint_positions,
            timestamp=timestamp,
        )
        return self.step_request(req)

    def step_request(self, request: policy_pb2.StepRequest) -> StepResult:
        """Send a prebuilt ``StepRequest``."""
        t0 = time.perf_counter()
        resp = self._unary("Step", request)
        return parse_step_response(resp, round_trip_ms=(time.perf_counter() - t0) * 1e3)

    def stream(self, episode_id: str, *, stream_timeout_s: Optional[float] = None) -> "StreamSession":
        """Open a ``StreamSteps`` session for ``episode_id`` (one request, one response, in order).
        ``stream_timeout_s`` bounds the whole stream (default: none; each step has ``timeout_s``)."""
        return StreamSession(self, episode_id, stream_timeout_s=stream_timeout_s)

    def end_episode(self, episode_id: str, success: Optional[bool] = None) -> EpisodeSummary:
        """``EndEpisode``; ``success`` is the controller's judgement if known."""
        req = policy_pb2.EndEpisodeRequest(episode_id=episode_id)
        if success is not None:
            req.success = bool(success)
        return _parse_end(self._unary("EndEpisode", req))

    def world_state(self, episode_id: str) -> Dict[str, Any]:
        """``GetWorldState`` decoded by :func:`decode_world_state`."""
        return decode_world_state(self._unary("GetWorldState", policy_pb2.GetWorldStateRequest(episode_id=episode_id)))

    def close(self) -> None:
        """Close the channel (idempotent)."""
        if not self._closed:
            self._closed = True
            self._channel.close()

    def __enter__(self) -> "PolicyClient":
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
        self._requests: "queue.Queue[Any]" = queue.Queue()
        self._responses: "queue.Queue[Any]" = queue.Queue()
        self._reader: Optional[threading.Thread] = None
        self._closed = False

    def _open(self) -> None:
        requests: "queue.Queue[Any]" = queue.Queue()
        responses: "queue.Queue[Any]" = queue.Queue()
        call = self._client._stub.StreamSteps(
            iter(requests.get, _END), timeout=self._stream_timeout_s, metadata=self._client._metadata
        )
        reader = threading.Thread(target=self._read, args=(call, responses), name="atlasvla-stream-reader", daemon=True)
        reader.start()
        self._requests, self._responses, self._call, self._reader = requests, responses, call, reader

    @staticmethod
    def _read(call: Any, out: "queue.Queue[Any]") -> None:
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

    def step(
        self,
        step_index: int,
        rgb: Any,
        *,
        ee_pose: Any,
        gripper: float,
        depth: Any = None,
        joint_positions: Sequence[float] = (),
        timestamp: Optional[float] = None,
    ) -> StepResult:
        """Send one step on the stream and wait for its response; arguments as :meth:`PolicyClient.step`."""
        req = self._client.build_step_request(
            self.episode_id,
            step_index,
            rgb,
            ee_pose=ee_pose,
            gripper=gripper,
            depth=depth,
            joint_positions=joint_positions,
            timestamp=timestamp,
        )
        return self.step_request(req)

    def step_request(self, request: policy_pb2.StepRequest) -> StepResult:
        """Send a prebuilt ``StepRequest`` on the stream."""
        if self._closed:
            raise PolicyError(grpc.StatusCode.CANCELLED, "stream session is closed", "StreamSteps")
        t0 = time.perf_counter()
        attempt = 0
        while True:
            if self._call is None:
                self._open()
            self._requests.put(request)
            try:
                item = self._responses.get(timeout=self._client.timeout_s)
            except queue.Empty:
                self._teardown()
                raise PolicyError(
                    grpc.StatusCode.DEADLINE_EXCEEDED,
                    f"no response to step {request.step_index} within {self._client.timeout_s:g} s",
                    "StreamSteps",
                ) from None
            if isinstance(item, policy_pb2.StepResponse):
                if item.step_index != request.step_index:
                    self._teardown()
                    raise ContractError(
                        "step_index", f"stream answered step {item.step_index} to request {request.step_index}"
                    )
                return parse_step_response(item, round_trip_ms=(time.perf_counter() - t0) * 1e3)
            self._teardown()
            if item is _EOF:
                raise PolicyError(grpc.StatusCode.UNKNOWN, "server closed the stream without answering", "StreamSteps")
            assert isinstance(item, grpc.RpcError)
            if item.code() == grpc.StatusCode.UNAVAILABLE and attempt < self._client.retries:
                time.sleep(self._client._backoff(attempt))
                attempt += 1
                continue
            raise _rpc_error(item, "StreamSteps") from item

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

    def __enter__(self) -> "StreamSession":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


# ------------------------------------------------------------------------------------------------
# Async client
# ------------------------------------------------------------------------------------------------


class AsyncPolicyClient(_ClientBase):
    """``grpc.aio`` client with the same methods as :class:`PolicyClient` (coroutines).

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
        attempt = 0
        while True:
            try:
                return await fn(request, timeout=self.timeout_s, metadata=self._metadata)
            except grpc.RpcError as exc:
                if exc.code() == grpc.StatusCode.UNAVAILABLE and attempt < self.retries:
                    await asyncio.sleep(self._backoff(attempt))
                    attempt += 1
                    continue
                raise _rpc_error(exc, method) from exc

    async def server_info(self) -> policy_pb2.ServerInfo:
        """``GetServerInfo``."""
        return await self._unary("GetServerInfo", policy_pb2.GetServerInfoRequest())

    async def start_episode(
        self, instruction: str, intrinsics: Any, hand_to_camera: Any, robot_id: str = "", seed: int = 0
    ) -> Episode:
        """``StartEpisode``; returns an :class:`Episode` whose methods return awaitables."""
        req = self.build_start_request(instruction, intrinsics, hand_to_camera, robot_id, seed)
        resp = await self._unary("StartEpisode", req)
        return Episode(resp.episode_id, resp.server, resp.idle_timeout_s, self, resp)

    async def step(
        self,
        episode_id: str,
        step_index: int,
        rgb: Any,
        *,
        ee_pose: Any,
        gripper: float,
        depth: Any = None,
        joint_positions: Sequence[float] = (),
        timestamp: Optional[float] = None,
    ) -> StepResult:
        """Unary ``Step``; arguments as :meth:`PolicyClient.step`."""
        req = self.build_step_request(
            episode_id,
            step_index,
            rgb,
            ee_pose=ee_pose,
            gripper=gripper,
            depth=depth,
            joint_positions=joint_positions,
            timestamp=timestamp,
        )
        return await self.step_request(req)

    async def step_request(self, request: policy_pb2.StepRequest) -> StepResult:
        """Send a prebuilt ``StepRequest``."""
        t0 = time.perf_counter()
        resp = await self._unary("Step", request)
        return parse_step_response(resp, round_trip_ms=(time.perf_counter() - t0) * 1e3)

    def stream(self, episode_id: str, *, stream_timeout_s: Optional[float] = None) -> "AsyncStreamSession":
        """An :class:`AsyncStreamSession` (opened lazily; use ``async with``)."""
        return AsyncStreamSession(self, episode_id, stream_timeout_s=stream_timeout_s)

    async def end_episode(self, episode_id: str, success: Optional[bool] = None) -> EpisodeSummary:
        """``EndEpisode``."""
        req = policy_pb2.EndEpisodeRequest(episode_id=episode_id)
        if success is not None:
            req.success = bool(success)
        return _parse_end(await self._unary("EndEpisode", req))

    async def world_state(self, episode_id: str) -> Dict[str, Any]:
        """``GetWorldState`` decoded by :func:`decode_world_state`."""
        ws = await self._unary("GetWorldState", policy_pb2.GetWorldStateRequest(episode_id=episode_id))
        return decode_world_state(ws)

    async def close(self) -> None:
        """Close the channel (idempotent)."""
        if self._channel is not None:
            channel, self._channel, self._stub = self._channel, None, None
            await channel.close()

    async def __aenter__(self) -> "AsyncPolicyClient":
        return self

    async def __aexit__(self, *exc: Any) -> None:
        await self.close()


class AsyncStreamSession:
    """Async ``StreamSteps`` session; same semantics as :class:`StreamSession`."""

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

    async def step(
        self,
        step_index: int,
        rgb: Any,
        *,
        ee_pose: Any,
        gripper: float,
        depth: Any = None,
        joint_positions: Sequence[float] = (),
        timestamp: Optional[float] = None,
    ) -> StepResult:
        """Send one step and await its response; arguments as :meth:`PolicyClient.step`."""
        req = self._client.build_step_request(
            self.episode_id,
            step_index,
            rgb,
            ee_pose=ee_pose,
            gripper=gripper,
            depth=depth,
            joint_positions=joint_positions,
            timestamp=timestamp,
        )
        return await self.step_request(req)

    async def _exchange(self, request: policy_pb2.StepRequest) -> Any:
        await self._call.write(request)
        resp = await self._call.read()
        if resp is grpc.aio.EOF:
            code = await self._call.code()
            details = await self._call.details()
            raise PolicyError(code, details or "server closed the stream without answering", "StreamSteps")
        return resp

    async def step_request(self, request: policy_pb2.StepRequest) -> StepResult:
        """Send a prebuilt ``StepRequest`` on the stream."""
        if self._closed:
            raise PolicyError(grpc.StatusCode.CANCELLED, "stream session is closed", "StreamSteps")
        t0 = time.perf_counter()
        attempt = 0
        while True:
            if self._call is None:
                self._call = self._client._ensure().StreamSteps(
                    timeout=self._stream_timeout_s, metadata=self._client._metadata
                )
            try:
                resp = await asyncio.wait_for(self._exchange(request), timeout=self._client.timeout_s)
            except asyncio.TimeoutError:
                self._teardown()
                raise PolicyError(
                    grpc.StatusCode.DEADLINE_EXCEEDED,
                    f"no response to step {request.step_index} within {self._client.timeout_s:g} s",
                    "StreamSteps",
                ) from None
            except grpc.RpcError as exc:
                self._teardown()
                if exc.code() == grpc.StatusCode.UNAVAILABLE and attempt < self._client.retries:
                    await asyncio.sleep(self._client._backoff(attempt))
                    attempt += 1
                    continue
                raise _rpc_error(exc, "StreamSteps") from exc
            except (PolicyError, asyncio.InvalidStateError) as exc:
                self._teardown()
                if isinstance(exc, PolicyError):
                    raise
                raise PolicyError(grpc.StatusCode.UNKNOWN, f"stream already finished: {exc}", "StreamSteps") from exc
            if resp.step_index != request.step_index:
                self._teardown()
                raise ContractError(
                    "step_index", f"stream answered step {resp.step_index} to request {request.step_index}"
                )
            return parse_step_response(resp, round_trip_ms=(time.perf_counter() - t0) * 1e3)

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

    async def __aenter__(self) -> "AsyncStreamSession":
        return self

    async def __aexit__(self, *exc: Any) -> None:
        await self.close()
