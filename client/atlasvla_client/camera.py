"""Pinhole camera intrinsics as the service takes them (numpy only; shared by the simulator bridges)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Dict

import numpy as np

__all__ = ["CameraIntrinsics"]


@dataclass(frozen=True)
class CameraIntrinsics:
    """Pinhole intrinsics for images of exactly ``width`` x ``height`` pixels (OpenCV frame)."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    @classmethod
    def from_vertical_fov(cls, fov_deg: float, width: int, height: int) -> "CameraIntrinsics":
        """Square pixels, principal point at the image centre, vertical field of view ``fov_deg`` (pybullet's
        ``fov``, MuJoCo's ``fovy``)."""
        f = (height / 2.0) / math.tan(math.radians(fov_deg) / 2.0)
        return cls(fx=f, fy=f, cx=width / 2.0, cy=height / 2.0, width=int(width), height=int(height))

    @property
    def matrix(self) -> np.ndarray:
        """K, 3x3."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def as_dict(self) -> Dict[str, float]:
        """``fx, fy, cx, cy, width, height``: what StartEpisode takes."""
        return dict(fx=self.fx, fy=self.fy, cx=self.cx, cy=self.cy, width=self.width, height=self.height)

    def project(self, points_cam: Any) -> np.ndarray:
        """Camera-frame points ``[N, 3]`` -> pixel coordinates ``[N, 2]`` (u, v)."""
        pts = np.asarray(points_cam, dtype=np.float64).reshape(-1, 3)
        return np.stack([self.fx * pts[:, 0] / pts[:, 2] + self.cx, self.fy * pts[:, 1] / pts[:, 2] + self.cy], 1)
