"""Episode videos: wrist view beside the third-person view, saved as MP4 or GIF with imageio."""

from __future__ import annotations

import logging
import os
from typing import List, Optional, Sequence

import numpy as np
import numpy.typing as npt

__all__ = ["compose_frame", "save_video"]

log = logging.getLogger(__name__)


def _resize_to_height(img: np.ndarray, h: int) -> np.ndarray:
    if img.shape[0] == h:
        return img
    import cv2

    w = max(1, int(round(img.shape[1] * h / img.shape[0])))
    return cv2.resize(img, (w, h), interpolation=cv2.INTER_NEAREST if img.shape[0] < h else cv2.INTER_AREA)


def compose_frame(wrist: Optional[np.ndarray], third: Optional[np.ndarray]) -> np.ndarray:
    """Side by side: wrist RGB scaled to the third-person height, then the third-person RGB."""
    parts = [x for x in (wrist, third) if x is not None]
    if not parts:
        raise ValueError("nothing to compose")
    h = max(x.shape[0] for x in parts)
    return np.concatenate([_resize_to_height(np.asarray(x, np.uint8), h) for x in parts], axis=1)


def save_video(path: str, frames: Sequence[np.ndarray], fps: float = 10.0) -> str:
    """Write uint8 RGB frames to ``path``: ``.gif`` via imageio's pillow plugin, anything else
    (``.mp4``) via imageio-ffmpeg when installed, falling back to a GIF next to it otherwise.
    Returns the path written."""
    import imageio.v2 as imageio

    if not frames:
        raise ValueError("no frames to save")
    arrays = [np.asarray(f, dtype=np.uint8) for f in frames]
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    if not path.lower().endswith(".gif"):
        try:
            # even frame sizes keep H.264 encoders happy
            h, w = arrays[0].shape[:2]
            frames_even: List[npt.ArrayLike] = [f[: h - h % 2, : w - w % 2] for f in arrays]
            imageio.mimsave(path, frames_even, fps=fps, macro_block_size=1)
            return path
        except Exception as exc:  # no ffmpeg backend: fall back to GIF
            gif = os.path.splitext(path)[0] + ".gif"
            log.warning("cannot write %s (%s); writing %s instead", path, exc, gif)
            path = gif
    gif_frames: List[npt.ArrayLike] = list(arrays)
    imageio.mimsave(path, gif_frames, duration=1000.0 / fps, loop=0)
    return path
