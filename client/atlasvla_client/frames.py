"""Frames to the model's input size with the service's own filters, so that a client can do it before sending.

The server brings every frame to the model's S x S input (``ServerInfo.image_height`` / ``image_width``) with these
functions (``atlasvla.model.preprocess``, which training uses too). A client that applies them itself, and starts
its episodes with :func:`scale_intrinsics` of its camera, sends S x S frames that the server takes as they are:
for raw and PNG frames the network sees the same input bit for bit, for JPEG the encoding is of the smaller frame.
It costs the client the resize and saves the server the decode of the larger frame and the resize (0.2 ms for a
224 x 224 frame, several ms for a 640 x 480 one, per step and robot) and the network the bytes
(``PolicyClient(..., resize_to_model=True)`` does it).

- RGB: area averaging (``cv2.INTER_AREA``: the right filter for shrinking).
- Depth: nearest neighbour (``cv2.INTER_NEAREST``): blending depths across an object's edge would invent points
  floating between the object and the table. Values are copied, not converted (uint16 millimetres stay so).
- Intrinsics: fx, cx scale by S / W and fy, cy by S / H. With pixel centres at (c + 0.5, r + 0.5) they scale
  exactly with the image.

A frame already at S x S is returned as it is. Needs ``opencv-python-headless`` (the ``jpeg`` extra).
"""

from __future__ import annotations

from typing import Any, Dict

import numpy as np

__all__ = ["resize_rgb", "resize_depth", "scale_intrinsics"]


def _cv2() -> Any:
    try:
        import cv2
    except ImportError as exc:  # pragma: no cover - the extra is installed wherever this runs in tests
        raise RuntimeError(
            "resizing frames needs opencv-python-headless (pip install 'atlasvla-client[jpeg]')"
        ) from exc
    return cv2


def resize_rgb(rgb: np.ndarray, size: int) -> np.ndarray:
    """uint8 [H, W, 3] -> [size, size, 3], area-averaged."""
    if rgb.shape[0] == size and rgb.shape[1] == size:
        return rgb
    cv2 = _cv2()
    return cv2.resize(rgb, (size, size), interpolation=cv2.INTER_AREA)


def resize_depth(depth: np.ndarray, size: int) -> np.ndarray:
    """[H, W] (float metres or uint16 millimetres) -> [size, size] of the same dtype, nearest neighbour."""
    if depth.shape[0] == size and depth.shape[1] == size:
        return depth
    cv2 = _cv2()
    return cv2.resize(depth, (size, size), interpolation=cv2.INTER_NEAREST)


def scale_intrinsics(K: np.ndarray, width: int, height: int, size: int) -> np.ndarray:
    """float64 [3, 3] intrinsics of ``width`` x ``height`` frames -> those of the frames at ``size`` x ``size``
    (a new array; K is left alone)."""
    out = np.array(K, dtype=np.float64)  # [3, 3], a copy
    out[0] *= size / width  # fx, 0, cx
    out[1] *= size / height  # 0, fy, cy
    return out


def scaled_intrinsics_fields(fields: Dict[str, float], size: int) -> Dict[str, float]:
    """``fx, fy, cx, cy, width, height`` -> the same for frames at ``size`` x ``size``, by :func:`scale_intrinsics`
    (so the server's own scaling of them is by exactly 1)."""
    K = np.array([[fields["fx"], 0.0, fields["cx"]], [0.0, fields["fy"], fields["cy"]], [0.0, 0.0, 1.0]])
    S = scale_intrinsics(K, int(fields["width"]), int(fields["height"]), size)
    return dict(fx=float(S[0, 0]), fy=float(S[1, 1]), cx=float(S[0, 2]), cy=float(S[1, 2]), width=size, height=size)
