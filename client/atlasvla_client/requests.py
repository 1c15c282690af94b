"""Building the request messages of ``atlasvla.v1.PolicyService``, for the sync and the async client alike.

:class:`StepInput` is what one control step sends (frame, proprioception, optional depth);
:class:`RequestBuilder` turns it, and the episode start / end arguments, into proto messages, encoding
images and validating poses client-side so malformed input fails before it is sent.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field
from typing import Any, Dict, Optional, Sequence, Tuple

import numpy as np

from atlasvla_client._proto import policy_pb2
from atlasvla_client.contract import check_proprio, intrinsics_to_proto
from atlasvla_client.errors import ContractError
from atlasvla_client.frames import resize_depth, resize_rgb, scaled_intrinsics_fields
from atlasvla_client.images import ENCODINGS, encode_image
from atlasvla_client.tensors import DEFAULT_RIGID_TOL, check_rigid, matrix_to_proto, numpy_to_tensor

__all__ = ["StepInput", "step_input", "RequestBuilder", "MAX_REMEMBERED_EPISODES"]

#: Episodes whose camera size a builder that resizes remembers at most (the oldest are forgotten first).
MAX_REMEMBERED_EPISODES = 4096


@dataclass(frozen=True, eq=False)
class StepInput:
    """One control step's observation.

    Attributes:
        step_index: environment step, 0 for the first frame of the episode, then +1 per step.
        rgb: wrist RGB ``uint8 [H, W, 3]`` of the episode's intrinsics size, or a ready ``Image`` message.
        ee_pose: end-effector pose in the robot base frame, rigid 4x4, metres.
        gripper: opening in [0, 1], 0 = fully open, 1 = fully closed.
        depth: optional ``[H, W]`` float metres (sent as float32) or uint16 millimetres, or a
            ``Tensor`` message; 0 marks missing readings.
        joint_positions: arm joint angles, radians (informational).
        timestamp: capture time, seconds since the Unix epoch; ``None`` sends the time of building.
    """

    step_index: int
    rgb: Any
    ee_pose: Any
    gripper: float
    depth: Any = None
    joint_positions: Sequence[float] = ()
    timestamp: Optional[float] = None


def step_input(*args: Any, **kwargs: Any) -> StepInput:
    """The :class:`StepInput` of a step call: a single ``StepInput`` argument as it is, otherwise
    ``StepInput(*args, **kwargs)``, the keyword form ``step(t, rgb, ee_pose=T, gripper=g, depth=d)``."""
    if len(args) == 1 and not kwargs and isinstance(args[0], StepInput):
        return args[0]
    return StepInput(*args, **kwargs)


def _depth_to_proto(depth: Any, out: policy_pb2.Tensor, resize: Optional[Tuple[int, int, int]] = None) -> None:
    if isinstance(depth, policy_pb2.Tensor):
        out.CopyFrom(depth)
        return
    d = np.asarray(depth)
    if d.ndim != 2:
        raise ContractError("depth", f"expected shape [H, W], got {list(d.shape)}")
    if d.dtype != np.uint16:
        if d.dtype.kind not in "fiu":
            raise ContractError("depth", f"expected float metres or uint16 millimetres, got {d.dtype}")
        d = d.astype(np.float32, copy=False)
    if resize is not None:
        d = resize_depth(_camera_sized(d, resize, "depth"), resize[2])
    numpy_to_tensor(d, out=out)


def _camera_sized(frame: np.ndarray, resize: Tuple[int, int, int], name: str) -> np.ndarray:
    """``frame`` if it is of the camera size (H, W) the episode was started with, else a ContractError."""
    if tuple(frame.shape[:2]) != resize[:2]:
        h, w = frame.shape[:2]
        raise ContractError(name, f"frame is {h}x{w} (HxW), the episode's intrinsics are {resize[0]}x{resize[1]}")
    return frame


@dataclass(frozen=True)
class RequestBuilder:
    """Builds ``StartEpisodeRequest``, ``StepRequest`` and ``EndEpisodeRequest`` messages.

    Attributes:
        image_encoding: how numpy frames are sent: ``"jpeg"``, ``"png"`` or ``"raw"``.
        jpeg_quality: 1..100, for ``image_encoding="jpeg"``.
        validate: check poses and gripper client-side (``ContractError`` before sending).
        rigid_tol: tolerance of the pose rigidity check (see ``check_rigid``).

    Episodes whose start request went through :meth:`resize_start` and then :meth:`remember_resize` send their numpy
    frames at S x S (:mod:`atlasvla_client.frames`, the service's own filters) and were started with the
    intrinsics of that size; :meth:`forget` after ``EndEpisode``.
    """

    image_encoding: str = "jpeg"
    jpeg_quality: int = 90
    validate: bool = True
    rigid_tol: float = DEFAULT_RIGID_TOL
    # episode id -> (camera height, camera width, S) of the episodes whose frames are resized before sending
    _resized: Dict[str, Tuple[int, int, int]] = field(default_factory=dict, repr=False, compare=False)
    _lock: Any = field(default_factory=threading.Lock, repr=False, compare=False)

    def __post_init__(self) -> None:
        if self.image_encoding not in ENCODINGS:
            raise ValueError(f"image_encoding must be one of {ENCODINGS}, got {self.image_encoding!r}")
        if not 1 <= int(self.jpeg_quality) <= 100:
            raise ValueError(f"jpeg_quality must be in 1..100, got {self.jpeg_quality}")

    def start_episode(
        self, instruction: str, intrinsics: Any, hand_to_camera: Any, robot_id: str = "", seed: int = 0
    ) -> policy_pb2.StartEpisodeRequest:
        """A ``StartEpisodeRequest``. ``intrinsics``: a mapping or object with ``fx, fy, cx, cy``
        (pixels) and ``width, height`` (pixels), or an ``Intrinsics`` message; ``hand_to_camera``:
        the camera pose in the end-effector frame, rigid 4x4, metres; ``seed`` seeds the server's
        action noise for the episode."""
        req = policy_pb2.StartEpisodeRequest(instruction=instruction, robot_id=robot_id, seed=int(seed))
        intrinsics_to_proto(intrinsics, out=req.intrinsics)
        if self.validate:
            check_rigid(hand_to_camera, field="hand_to_camera", tol=self.rigid_tol)
        matrix_to_proto(hand_to_camera, out=req.hand_to_camera)
        return req

    def step(self, episode_id: str, inp: StepInput, *, memory_only: bool = False) -> policy_pb2.StepRequest:
        """A ``StepRequest`` for ``inp``. ``memory_only``: the caller needs no action chunk for this
        frame; the server updates the episode's memory and answers without actions."""
        req = policy_pb2.StepRequest(
            episode_id=episode_id,
            step_index=int(inp.step_index),
            timestamp=time.time() if inp.timestamp is None else float(inp.timestamp),
            memory_only=bool(memory_only),
        )
        resize = self._resized.get(episode_id)
        if isinstance(inp.rgb, policy_pb2.Image):
            req.wrist_rgb.CopyFrom(inp.rgb)  # sent as it is: of the size the episode was started with
        else:
            rgb = (
                inp.rgb
                if resize is None
                else resize_rgb(_camera_sized(np.asarray(inp.rgb), resize, "wrist_rgb"), resize[2])
            )
            encode_image(rgb, self.image_encoding, quality=self.jpeg_quality, out=req.wrist_rgb)
        if inp.depth is not None:
            _depth_to_proto(inp.depth, req.depth, resize)
        matrix_to_proto(inp.ee_pose, out=req.proprio.ee_pose)
        req.proprio.gripper = float(inp.gripper)
        req.proprio.joint_positions.extend(float(q) for q in inp.joint_positions)
        if self.validate:
            check_proprio(req.proprio, tol=self.rigid_tol)
        return req

    @staticmethod
    def resize_start(req: policy_pb2.StartEpisodeRequest, size: int) -> Optional[Tuple[int, int]]:
        """The episode of ``req`` will send its frames at ``size`` x ``size``: its intrinsics are scaled to that size
        in place. Returns the camera's (height, width), or None when the camera is of that size already."""
        k = req.intrinsics
        camera = (int(k.height), int(k.width))
        if camera == (size, size):
            return None
        fields = dict(fx=k.fx, fy=k.fy, cx=k.cx, cy=k.cy, width=k.width, height=k.height)
        intrinsics_to_proto(scaled_intrinsics_fields(fields, int(size)), out=k)
        return camera

    def remember_resize(self, episode_id: str, camera_hw: Tuple[int, int], size: int) -> None:
        """After a ``StartEpisode`` resized by :meth:`resize_start`: the numpy frames of ``episode_id`` (of the
        camera's ``camera_hw``) are resized to ``size`` x ``size`` before they are encoded."""
        with self._lock:
            self._resized[episode_id] = (int(camera_hw[0]), int(camera_hw[1]), int(size))
            while len(self._resized) > MAX_REMEMBERED_EPISODES:
                del self._resized[next(iter(self._resized))]

    def forget(self, episode_id: str) -> None:
        """After ``EndEpisode``."""
        with self._lock:
            self._resized.pop(episode_id, None)

    @staticmethod
    def end_episode(episode_id: str, success: Optional[bool] = None) -> policy_pb2.EndEpisodeRequest:
        """An ``EndEpisodeRequest``; ``success`` is the controller's judgement when known."""
        req = policy_pb2.EndEpisodeRequest(episode_id=episode_id)
        if success is not None:
            req.success = bool(success)
        return req
