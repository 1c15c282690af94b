"""Frames to the model's input resolution: the one preprocessing step of serving and training.

`AtlasPolicy.step` (one frame per episode) and `training.clips.prepare_episode` (a whole recorded
episode) both call `preprocess_frames`, so a network trained on recorded episodes sees exactly the
input it is served on the same frames.

The filters and the intrinsics' scaling are the client's (`atlasvla_client.frames`: RGB area-averaged, depth
nearest-neighbour, fx, fy, cx, cy scaled with the image; pixel centres at (c + 0.5, r + 0.5) as in geometry.py), so
that a client may bring its frames to S x S itself before sending and the network sees the same input. Non-finite
depth (nan, +-inf) becomes 0, which the network reads as "missing". Frames already at S x S are left as they are.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from atlasvla_client.frames import resize_depth, resize_rgb, scale_intrinsics


@dataclass(frozen=True)
class ModelFrames:
    """Frames at model resolution S."""

    rgb: np.ndarray  # uint8 [T, S, S, 3], RGB
    depth: np.ndarray | None  # float32 [T, S, S] metres, 0 = missing; None when no depth was given
    K: np.ndarray  # float64 [3, 3] intrinsics at S x S


def preprocess_frames(rgb: np.ndarray, depth: np.ndarray | None, K: np.ndarray, size: int) -> ModelFrames:
    """rgb uint8 [T, H, W, 3], depth float [T, H, W] metres (or None), K [3, 3] intrinsics of the
    H x W frames -> the same T frames at size x size (see the module docstring)."""
    if rgb.ndim != 4 or rgb.shape[-1] != 3:
        raise ValueError(f"rgb must be [T, H, W, 3], got {list(rgb.shape)}")
    H, W = int(rgb.shape[1]), int(rgb.shape[2])
    resize = (H, W) != (size, size)
    out_rgb = np.stack([resize_rgb(f, size) for f in rgb]) if resize else rgb
    out_depth = None
    if depth is not None:
        d = np.nan_to_num(np.asarray(depth).astype(np.float32), nan=0.0, posinf=0.0, neginf=0.0)  # [T, H, W]
        out_depth = np.stack([resize_depth(f, size) for f in d]) if resize else d
    return ModelFrames(out_rgb, out_depth, scale_intrinsics(K, W, H, size))


def intrinsics_matrix(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    """Pinhole intrinsics -> float64 [3, 3]."""
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]], np.float64)
