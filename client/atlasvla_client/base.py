"""What the sync and the async client share: configuration, channel credentials and options, the
request builder, the retry policy and the call metadata (bearer token, ``x-robot-id`` routing key)."""

from __future__ import annotations

import math
import os
import re
import threading
from typing import Any, Dict, List, Optional, Tuple, Union
from urllib.parse import quote

import grpc

from atlasvla_client._proto import policy_pb2
from atlasvla_client.errors import ContractError, PolicyError
from atlasvla_client.requests import RequestBuilder
from atlasvla_client.retry import RetryPolicy, deadline_hint
from atlasvla_client.tensors import DEFAULT_RIGID_TOL

__all__ = [
    "ClientBase",
    "DEFAULT_MAX_MESSAGE_BYTES",
    "PathOrBytes",
    "REPLICA_METADATA_KEY",
    "ROBOT_ID_METADATA_KEY",
    "StreamErrors",
    "robot_id_metadata_value",
]

#: Default send / receive limit, bytes (a 224x224 raw frame plus depth is ~250 KB).
DEFAULT_MAX_MESSAGE_BYTES = 32 * 1024 * 1024
USER_AGENT = "atlasvla-client/0.1.0"
#: Request metadata carrying the robot id on every call: a fleet's routing proxy hashes on it.
ROBOT_ID_METADATA_KEY = "x-robot-id"
#: Response (initial) metadata naming the server replica that answered.
REPLICA_METADATA_KEY = "x-atlasvla-replica"
#: Episodes whose routing key a client remembers at most (the oldest are forgotten first).
MAX_REMEMBERED_ROUTES = 4096
_METADATA_VALUE = re.compile(r"[!-~]*")

PathOrBytes = Union[str, "os.PathLike[str]", bytes]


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


def robot_id_metadata_value(robot_id: str) -> str:
    """``robot_id`` as an ``x-robot-id`` metadata value: printable ASCII without spaces as it is, anything else
    percent-encoded (UTF-8), so every robot id maps to one valid, stable value."""
    if _METADATA_VALUE.fullmatch(robot_id):
        return robot_id
    return quote(robot_id, safe="")


class StreamErrors:
    """The client-side failures of a ``StreamSteps`` session, as :class:`PolicyError` / :class:`ContractError`."""

    METHOD = "StreamSteps"

    @classmethod
    def closed(cls) -> PolicyError:
        """The session was closed by the caller."""
        return PolicyError(grpc.StatusCode.CANCELLED, "stream session is closed", cls.METHOD)

    @classmethod
    def no_answer(cls, request: policy_pb2.StepRequest, timeout_s: float) -> PolicyError:
        """No response within the per-step deadline."""
        return PolicyError(
            grpc.StatusCode.DEADLINE_EXCEEDED,
            f"no response to step {request.step_index} within {timeout_s:g} s ({deadline_hint(timeout_s)})",
            cls.METHOD,
        )

    @staticmethod
    def mismatch(request: policy_pb2.StepRequest, resp: policy_pb2.StepResponse) -> Optional[ContractError]:
        """A stream answers its requests in order: the ``ContractError`` if ``resp`` is for another step."""
        if resp.step_index == request.step_index:
            return None
        return ContractError("step_index", f"stream answered step {resp.step_index} to request {request.step_index}")


class ClientBase:
    """Configuration, channel credentials, request building and retrying shared by both clients.

    Every call carries metadata ``x-robot-id`` (see :meth:`routing_key`): behind a fleet's routing proxy
    (``deploy/nginx/atlasvla.conf``) it sends all calls of one robot to the replica holding its episodes.

    Attributes:
        requests: the :class:`~atlasvla_client.requests.RequestBuilder` (image encoding, validation).
        retry: the :class:`~atlasvla_client.retry.RetryPolicy` of every call.
        robot_id: the ``robot_id`` option (None: taken from :meth:`start_episode` calls).
    """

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
        robot_id: Optional[str] = None,
        resize_to_model: bool = False,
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
            timeout_s: deadline of each call attempt (for streams: of each step), seconds. The default suits
                the bundled tiny model (a step takes tens of ms); a step of the paper preset takes tens of
                seconds to minutes on a CPU: set it above the server's step time (``timing.total_ms`` of a
                step, or the server's ``atlasvla_step_latency_seconds``).
            retries: extra attempts on ``UNAVAILABLE`` (0 disables retrying).
            backoff_initial_s, backoff_max_s: exponential backoff between attempts, seconds
                (doubled per attempt, capped, with 50-100 % jitter).
            jpeg_quality: 1..100, for ``image_encoding="jpeg"``.
            image_encoding: how numpy frames are sent: ``"jpeg"``, ``"png"`` or ``"raw"``.
            max_message_bytes: channel send / receive limit, bytes.
            validate: check poses / gripper / intrinsics client-side before sending (fail fast).
            rigid_tol: tolerance of the client-side pose rigidity check (see ``check_rigid``).
            robot_id: the routing key sent as metadata ``x-robot-id`` on every call. With token auth give the
                robot id the token maps to on the server (the client cannot know it from the token). Default:
                the ``robot_id`` given to ``start_episode`` (per episode for its calls; the latest one for calls
                of no known episode), else empty. A fleet proxy cannot keep calls with an empty key on one
                replica, so clients behind one set either this option or ``start_episode(robot_id=...)``.
            resize_to_model: bring numpy frames (RGB and depth) to the model's input size before encoding them,
                with the service's own filters (:mod:`atlasvla_client.frames`), and start episodes with the
                intrinsics of that size. The server then decodes a smaller frame and resizes nothing; the network
                sees the same input (bit for bit for raw and PNG frames). The size comes from ``GetServerInfo``,
                asked once, at the first ``start_episode``. Needs opencv (the ``jpeg`` extra). Frames given as
                ready ``Image`` / ``Tensor`` messages are sent as they are, so must be of the model's size.
        """
        if not (timeout_s > 0 and math.isfinite(timeout_s)):
            raise ValueError(f"timeout_s must be finite and > 0, got {timeout_s}")
        if (tls_client_cert is None) != (tls_client_key is None):
            raise ValueError("mutual TLS needs both tls_client_cert and tls_client_key")
        if token is not None and (not token or any(c in token for c in "\r\n")):
            raise ValueError("token must be a non-empty single-line string")
        self.requests = RequestBuilder(image_encoding, int(jpeg_quality), bool(validate), float(rigid_tol))
        self.retry = RetryPolicy(int(retries), float(backoff_initial_s), float(backoff_max_s))
        self.target = target
        self.timeout_s = float(timeout_s)
        self.max_message_bytes = int(max_message_bytes)
        self._metadata: Tuple[Tuple[str, str], ...] = (("authorization", f"Bearer {token}"),) if token else ()
        self.robot_id = robot_id
        self.resize_to_model = bool(resize_to_model)
        self._model_size: Optional[int] = None
        self._fixed_route = None if robot_id is None else robot_id_metadata_value(str(robot_id))
        self._latest_route = ""
        self._routes: Dict[str, str] = {}
        self._routes_lock = threading.Lock()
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
            ("grpc.primary_user_agent", USER_AGENT),
        ]
        if server_name_override:
            opts.append(("grpc.ssl_target_name_override", server_name_override))
        self._options = tuple(opts)

    def routing_key(self, episode_id: str = "") -> str:
        """The ``x-robot-id`` value of a call for ``episode_id``: the ``robot_id`` option, else the robot id
        that episode was started with, else that of the latest ``start_episode``, else empty."""
        if self._fixed_route is not None:
            return self._fixed_route
        with self._routes_lock:
            return self._routes.get(episode_id, self._latest_route)

    def call_metadata(self, episode_id: str = "") -> Tuple[Tuple[str, str], ...]:
        """The metadata of a call for ``episode_id``: the bearer token and ``x-robot-id``."""
        return self._metadata + ((ROBOT_ID_METADATA_KEY, self.routing_key(episode_id)),)

    def request_metadata(self, request: Any) -> Tuple[Tuple[str, str], ...]:
        """The metadata of a unary call sending ``request``: :meth:`call_metadata` of its ``episode_id``; a
        ``StartEpisodeRequest`` is routed by its own ``robot_id`` unless the ``robot_id`` option is set."""
        if self._fixed_route is None and isinstance(request, policy_pb2.StartEpisodeRequest) and request.robot_id:
            return self._metadata + ((ROBOT_ID_METADATA_KEY, robot_id_metadata_value(request.robot_id)),)
        return self.call_metadata(str(getattr(request, "episode_id", "")))

    def _remember_route(self, episode_id: str, robot_id: str) -> None:
        """After ``StartEpisode``: later calls of ``episode_id`` are routed by ``robot_id``."""
        if self._fixed_route is not None or not robot_id:
            return
        key = robot_id_metadata_value(robot_id)
        with self._routes_lock:
            self._latest_route = key
            self._routes[episode_id] = key
            while len(self._routes) > MAX_REMEMBERED_ROUTES:
                del self._routes[next(iter(self._routes))]

    def _forget_route(self, episode_id: str) -> None:
        """After ``EndEpisode``: the episode is gone from the server."""
        with self._routes_lock:
            self._routes.pop(episode_id, None)
        self.requests.forget(episode_id)

    def _learn_model_size(self, info: policy_pb2.ServerInfo) -> int:
        """The model's square input size from ``ServerInfo`` (``resize_to_model``), remembered."""
        h, w = int(info.image_height), int(info.image_width)
        if h <= 0 or h != w:
            raise ContractError("image_height", f"resize_to_model needs a square model input, the server has {h}x{w}")
        self._model_size = h
        return h

    def _start_request(
        self, instruction: str, intrinsics: Any, hand_to_camera: Any, robot_id: str, seed: int
    ) -> Tuple[policy_pb2.StartEpisodeRequest, Optional[Tuple[int, int]]]:
        """The ``StartEpisodeRequest`` (``resize_to_model``: with the intrinsics at the model's size, which
        :meth:`_learn_model_size` has set) and the camera's (height, width) when its frames are to be resized."""
        req = self.requests.start_episode(instruction, intrinsics, hand_to_camera, robot_id, seed)
        size = self._model_size if self.resize_to_model else None
        return req, None if size is None else self.requests.resize_start(req, size)

    def _started(self, resp: policy_pb2.StartEpisodeResponse, req: policy_pb2.StartEpisodeRequest, camera: Any) -> None:
        """After ``StartEpisode``: its route, and the resize of its frames."""
        self._remember_route(resp.episode_id, req.robot_id)
        if camera is not None and self._model_size is not None:
            self.requests.remember_resize(resp.episode_id, camera, self._model_size)
