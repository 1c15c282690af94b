"""Request validation: everything a request carries is checked here, before anything touches the model.

``validate_start`` turns a StartEpisodeRequest into the model's ``EpisodeSpec``; ``validate_step`` turns a
StepRequest into the model's ``Observation`` (its ``step`` is the request's ``step_index``). Every failure is
a ``ServiceError(INVALID_ARGUMENT, "<field>: <reason>")`` naming the field, and nothing about the episode
changes, so the caller can fix the request and carry on. The tensor / matrix checks are the client's
wire-contract validators (``atlasvla_client.tensors``, ``atlasvla_client.images``,
``atlasvla_client.contract``): the server imports the contract, never the reverse.
"""

from __future__ import annotations

import math

import numpy as np

from atlasvla.model.policy import EpisodeSpec, Observation
from atlasvla_client._proto import policy_pb2
from atlasvla_client.contract import MAX_IMAGE_SIDE, check_intrinsics, check_proprio
from atlasvla_client.errors import ContractError
from atlasvla_client.images import decode_image
from atlasvla_client.tensors import proto_to_matrix, tensor_to_numpy

from .errors import ServiceError, invalid

__all__ = [
    "validate_start",
    "validate_step",
    "check_message_size",
    "decode_wrist_image",
    "RIGID_TOL",
    "MAX_IMAGE_SIDE",
    "MAX_INSTRUCTION_CHARS",
    "MAX_JOINTS",
]

#: Pose rigidity tolerance (max |R^T R - I|, |det R - 1|, last-row deviation). Loose enough for
#: float32 poses from simulators, tight enough to reject scaled or sheared matrices.
RIGID_TOL = 1e-3
MAX_INSTRUCTION_CHARS = 2000
MAX_JOINTS = 64


def _wrap(exc: ContractError) -> ServiceError:
    return invalid(exc.field, exc.message)


def validate_start(req: policy_pb2.StartEpisodeRequest) -> EpisodeSpec:
    """The episode's constants: the stripped instruction, the wrist camera's intrinsics (frame sides up to
    ``MAX_IMAGE_SIDE``), its rigid pose in the end-effector frame and the seed."""
    instruction = req.instruction.strip()
    if not instruction:
        raise invalid("instruction", "must be a non-empty natural-language task")
    if len(instruction) > MAX_INSTRUCTION_CHARS:
        raise invalid("instruction", f"{len(instruction)} characters, over the limit of {MAX_INSTRUCTION_CHARS}")
    if not req.HasField("intrinsics"):
        raise invalid("intrinsics", "missing (fx, fy, cx, cy, width, height of the wrist camera)")
    try:
        fx, fy, cx, cy, width, height = check_intrinsics(req.intrinsics, max_side=MAX_IMAGE_SIDE)
    except ContractError as exc:
        raise _wrap(exc) from None
    if not req.HasField("hand_to_camera"):
        raise invalid("hand_to_camera", "missing (4x4 camera pose in the end-effector frame)")
    try:
        T = proto_to_matrix(req.hand_to_camera, field="hand_to_camera", rigid=True, tol=RIGID_TOL)
    except ContractError as exc:
        raise _wrap(exc) from None
    return EpisodeSpec(
        instruction=instruction,
        fx=float(fx),
        fy=float(fy),
        cx=float(cx),
        cy=float(cy),
        width=int(width),
        height=int(height),
        hand_to_camera=T,
        seed=int(req.seed),
    )


def check_message_size(req: policy_pb2.StepRequest, limit: int) -> None:
    """Reject a request over ``limit`` bytes, naming its largest field (the transport limit is higher)."""
    size = req.ByteSize()
    if size <= limit:
        return
    candidates = []
    if req.HasField("wrist_rgb"):
        which = req.wrist_rgb.WhichOneof("data") or "wrist_rgb"
        candidates.append((req.wrist_rgb.ByteSize(), f"wrist_rgb.{which}" if which != "wrist_rgb" else which))
    if req.HasField("depth"):
        candidates.append((req.depth.ByteSize(), "depth"))
    if req.HasField("proprio"):
        candidates.append((req.proprio.ByteSize(), "proprio"))
    field = max(candidates)[1] if candidates else "request"
    raise invalid(field, f"request is {size} bytes, over the server limit of {limit} bytes (max_message_bytes)")


# --- images ----------------------------------------------------------------------------------------


def decode_wrist_image(img: policy_pb2.Image, hw: tuple[int, int], field: str = "wrist_rgb") -> np.ndarray:
    """Decode and check a wrist frame: uint8 [H, W, 3] RGB of exactly the episode's size.

    The client's decoder checks the header size before decoding (no decompression bombs), rejects
    truncated JPEG, non-RGB PNG and malformed raw tensors, naming ``wrist_rgb.<encoding>``.
    """
    return decode_image(img, field=field, expected_hw=hw)


# --- steps -----------------------------------------------------------------------------------------


def validate_step(req: policy_pb2.StepRequest, spec: EpisodeSpec) -> Observation:
    """Decode and check one step's payload for an episode whose frames are ``spec.height x spec.width``.

    The RGB frame is C-contiguous uint8 [H, W, 3]; a raw frame is a read-only view of the request's bytes.
    Depth may be float32 metres or uint16 millimetres; non-positive readings mean missing (0 in the result).
    """
    H, W = spec.height, spec.width
    try:
        if not req.HasField("wrist_rgb"):
            raise ContractError("wrist_rgb", "missing (wrist camera frame: jpeg, png or raw)")
        if not req.HasField("proprio"):
            raise ContractError("proprio", "missing (ee_pose and gripper)")
        ee, g, _joints = check_proprio(req.proprio, tol=RIGID_TOL, max_joints=MAX_JOINTS)
        if not math.isfinite(req.timestamp):
            raise ContractError("timestamp", "must be finite")
        depth = None
        if req.HasField("depth"):
            d = tensor_to_numpy(
                req.depth,
                field="depth",
                allowed_dtypes=("float32", "uint16"),
                shape=(H, W),
                finite=True,
            )
            if d.dtype == np.uint16:
                depth = d.astype(np.float32) * np.float32(1e-3)  # millimetres -> metres
            else:
                depth = np.array(d, dtype=np.float32)  # writable copy, detached from the message buffer
            # Non-positive = missing reading (confidence 0). NaN / inf are rejected above (INVALID_ARGUMENT),
            # stricter than the client's decode_depth, which maps NaN to missing.
            np.maximum(depth, 0.0, out=depth)
        rgb = decode_wrist_image(req.wrist_rgb, (H, W))
    except ContractError as exc:
        raise _wrap(exc) from None
    # A raw frame stays a read-only view of the request's bytes (the model only reads it): no copy.
    return Observation(rgb=rgb, ee_pose=ee, gripper=float(g), step=int(req.step_index), depth=depth)
