"""Action normalisation with dataset statistics (stored in the checkpoint).

Pose dims 0..5: a_n = 2 (a - q01) / (q99 - q01) - 1, clipped to [-1, 1].
Gripper dim 6: kept binary: 0 (open) -> -1, 1 (close) -> +1; decoding thresholds at 0 -> {0, 1}.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

ACTION_NAMES = ("dx", "dy", "dz", "drx", "dry", "drz", "gripper")


@dataclass(frozen=True)
class ActionStats:
    q01: tuple[float, ...]  # 7 values (gripper entry unused, 0)
    q99: tuple[float, ...]

    def __post_init__(self) -> None:
        if len(self.q01) != 7 or len(self.q99) != 7:
            raise ValueError("action stats need 7 values for q01 and q99")
        lo, hi = np.asarray(self.q01[:6]), np.asarray(self.q99[:6])
        if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi)) and np.all(hi > lo)):
            raise ValueError("action stats must be finite with q99 > q01 for every pose dimension")

    @staticmethod
    def default() -> "ActionStats":
        """Used by untrained presets: +-2 cm and +-0.05 rad per step."""
        return ActionStats((-0.02,) * 3 + (-0.05,) * 3 + (0.0,), (0.02,) * 3 + (0.05,) * 3 + (1.0,))

    @staticmethod
    def from_actions(actions: np.ndarray) -> "ActionStats":
        a = np.asarray(actions, dtype=np.float64).reshape(-1, 7)
        lo, hi = np.quantile(a[:, :6], 0.01, axis=0), np.quantile(a[:, :6], 0.99, axis=0)
        hi = np.maximum(hi, lo + 1e-4)
        return ActionStats(tuple(lo.tolist()) + (0.0,), tuple(hi.tolist()) + (1.0,))

    def to_dict(self) -> dict[str, Any]:
        return {"names": list(ACTION_NAMES), "q01": list(self.q01), "q99": list(self.q99)}

    @staticmethod
    def from_dict(d: dict[str, Any]) -> "ActionStats":
        try:
            return ActionStats(tuple(float(x) for x in d["q01"]), tuple(float(x) for x in d["q99"]))
        except (KeyError, TypeError) as e:
            raise ValueError(f"bad normalisation stats: {e}") from e

    def normalize(self, a: np.ndarray) -> np.ndarray:
        a = np.asarray(a, dtype=np.float32)
        lo, hi = np.asarray(self.q01[:6], np.float32), np.asarray(self.q99[:6], np.float32)
        out = np.empty_like(a)
        out[..., :6] = np.clip(2 * (a[..., :6] - lo) / (hi - lo) - 1, -1, 1)
        out[..., 6] = np.where(a[..., 6] > 0.5, 1.0, -1.0)
        return out

    def unnormalize(self, a: np.ndarray) -> np.ndarray:
        a = np.asarray(a, dtype=np.float32)
        lo, hi = np.asarray(self.q01[:6], np.float32), np.asarray(self.q99[:6], np.float32)
        out = np.empty_like(a)
        out[..., :6] = (np.clip(a[..., :6], -1, 1) + 1) / 2 * (hi - lo) + lo
        out[..., 6] = (a[..., 6] > 0).astype(np.float32)
        return out
