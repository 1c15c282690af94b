"""Higher-level wire-contract validators shared by client and server.

Builds on :mod:`atlasvla_client.tensors` and :mod:`atlasvla_client.images`. Every function raises
:class:`~atlasvla_client.errors.ContractError` naming the offending field (dotted path as in the
proto, e.g. ``"proprio.ee_pose"``), so the server can map it onto ``INVALID_ARGUMENT`` verbatim.
"""

from __future__ import annotations

import math
from typing import Any, Mapping, Optional, Sequence, Tuple

import numpy as np

from atlasvla_client._proto import policy_pb2
from atlasvla_client.errors import ContractError
from atlasvla_client.tensors import DEFAULT_RIGID_TOL, proto_to_matrix, tensor_to_numpy

__all__ = [
    "ACTION_NAMES",
    "EPISODE_FORMAT",
    "EPISODE_SCHEMA_VERSION",
    "MAX_IMAGE_SIDE",
    "intrinsics_to_proto",
    "check_intrinsics",
    "check_proprio",
    "decode_depth",
]

#: Largest frame width / height of the service, pixels: the default bound of :func:`check_intrinsics`, which the
#: server validates every episode against.
MAX_IMAGE_SIDE = 4096

#: The seven DELTA_EE action dimensions, in order (``ACTION_MODE_DELTA_EE`` of policy.proto).
ACTION_NAMES = ("dx", "dy", "dz", "drx", "dry", "drz", "gripper")

#: ``format`` attribute and schema version of a demonstration episode file (``atlasvla.training.dataset``), shared
#: by the schema's writer (``atlasvla_client.envs.demonstrations``) and its reader (the training package).
EPISODE_FORMAT = "atlasvla-episode"
EPISODE_SCHEMA_VERSION = 1


def intrinsics_to_proto(intrinsics: Any, out: Optional[policy_pb2.Intrinsics] = None) -> policy_pb2.Intrinsics:
    """Build an ``Intrinsics`` message from a mapping or an object with ``fx, fy, cx, cy, width, height``.

    ``fx, fy, cx, cy`` are pixels; ``width, height`` the frame size in pixels. An ``Intrinsics``
    message is copied. Missing keys raise ``ValueError``; values are validated by
    :func:`check_intrinsics`.
    """
    msg = out if out is not None else policy_pb2.Intrinsics()
    if isinstance(intrinsics, policy_pb2.Intrinsics):
        msg.CopyFrom(intrinsics)
    else:
        keys = ("fx", "fy", "cx", "cy", "width", "height")
        if isinstance(intrinsics, Mapping):
            missing = [k for k in keys if k not in intrinsics]
            get = intrinsics.__getitem__
        else:
            missing = [k for k in keys if not hasattr(intrinsics, k)]
            get = lambda k: getattr(intrinsics, k)  # noqa: E731
        if missing:
            raise ValueError(f"intrinsics missing {missing} (need fx, fy, cx, cy in pixels and width, height)")
        msg.fx, msg.fy, msg.cx, msg.cy = (float(get(k)) for k in keys[:4])
        w, h = get("width"), get("height")
        if int(w) != w or int(h) != h or int(w) < 0 or int(h) < 0:
            raise ValueError(f"intrinsics width/height must be non-negative integers, got {w}x{h}")
        msg.width, msg.height = int(w), int(h)
    check_intrinsics(msg)
    return msg


def check_intrinsics(
    msg: policy_pb2.Intrinsics, field: str = "intrinsics", max_side: int = MAX_IMAGE_SIDE
) -> Tuple[float, float, float, float, int, int]:
    """Validate pinhole intrinsics: finite positive ``fx, fy``; finite ``cx, cy`` inside
    ``[0, width] x [0, height]``; ``1 <= width, height <= max_side``.

    Returns ``(fx, fy, cx, cy, width, height)``. Errors name ``field.<member>``.
    """
    if not isinstance(msg, policy_pb2.Intrinsics):
        raise ContractError(field, f"expected an Intrinsics message, got {type(msg).__name__}")
    for name in ("width", "height"):
        v = getattr(msg, name)
        if not 1 <= v <= max_side:
            raise ContractError(f"{field}.{name}", f"must be in 1..{max_side} pixels, got {v}")
    for name in ("fx", "fy"):
        v = getattr(msg, name)
        if not (math.isfinite(v) and v > 0):
            raise ContractError(f"{field}.{name}", f"focal length must be finite and > 0 pixels, got {v}")
    for name, bound in (("cx", msg.width), ("cy", msg.height)):
        v = getattr(msg, name)
        if not (math.isfinite(v) and 0 <= v <= bound):
            raise ContractError(
                f"{field}.{name}", f"principal point must be finite and in [0, {bound}] pixels, got {v}"
            )
    return msg.fx, msg.fy, msg.cx, msg.cy, int(msg.width), int(msg.height)


def check_proprio(
    msg: policy_pb2.Proprio,
    field: str = "proprio",
    *,
    tol: float = DEFAULT_RIGID_TOL,
    max_joints: int = 64,
) -> Tuple[np.ndarray, float, np.ndarray]:
    """Validate proprioception: ``ee_pose`` rigid (base frame, metres), ``gripper`` finite in
    ``[0, 1]`` (0 open, 1 closed), ``joint_positions`` finite radians, at most ``max_joints``.

    Returns ``(ee_pose float64 [4, 4], gripper, joint_positions float64 [J])``.
    """
    if not isinstance(msg, policy_pb2.Proprio):
        raise ContractError(field, f"expected a Proprio message, got {type(msg).__name__}")
    if not msg.HasField("ee_pose"):
        raise ContractError(f"{field}.ee_pose", "missing (required: end-effector pose in the base frame)")
    T = proto_to_matrix(msg.ee_pose, field=f"{field}.ee_pose", rigid=True, tol=tol)
    g = float(msg.gripper)
    if not (math.isfinite(g) and 0.0 <= g <= 1.0):
        raise ContractError(f"{field}.gripper", f"must be finite and in [0, 1] (0 open, 1 closed), got {g}")
    if len(msg.joint_positions) > max_joints:
        raise ContractError(f"{field}.joint_positions", f"{len(msg.joint_positions)} values exceed {max_joints}")
    joints = list(msg.joint_positions)
    if not all(map(math.isfinite, joints)):
        raise ContractError(f"{field}.joint_positions", "contains NaN or infinite values")
    return T, g, np.array(joints, dtype=np.float64)


def decode_depth(
    t: policy_pb2.Tensor,
    *,
    field: str = "depth",
    expected_hw: Optional[Sequence[int]] = None,
    max_elements: Optional[int] = None,
) -> np.ndarray:
    """Decode a depth tensor into float32 metres ``[H, W]``.

    Accepts ``DTYPE_FLOAT32`` metres or ``DTYPE_UINT16`` millimetres, shape ``[H, W]``
    (``expected_hw`` if given). Missing readings (0, negative, NaN) become 0.0 (confidence 0);
    +inf is rejected as a contract violation.
    """
    hw = (None, None) if expected_hw is None else (int(expected_hw[0]), int(expected_hw[1]))
    arr = tensor_to_numpy(
        t,
        field=field,
        allowed_dtypes=("DTYPE_FLOAT32", "DTYPE_UINT16"),
        ndim=2,
        shape=hw,
        max_elements=max_elements,
    )
    if arr.dtype == np.uint16:
        return arr.astype(np.float32) * np.float32(1e-3)
    if np.isinf(arr).any():
        raise ContractError(field, "contains infinite depth values (use 0 for missing readings)")
    out = np.array(arr, dtype=np.float32, copy=True)
    out[~(out > 0)] = 0.0  # NaN and non-positive -> missing
    return out
