"""Safety limits between the policy's DELTA_EE actions and a real arm's joint targets (numpy only).

One control step, in order (:func:`safe_target_pose`, then :func:`limit_joint_step` after inverse kinematics):

1. **Cartesian step limit.** The action's translation ``(dx, dy, dz)`` (metres, base frame) is scaled down to
   norm ``max_translation_m``; its rotation vector ``(drx, dry, drz)`` (radians, base frame) to norm
   ``max_rotation_rad``. The target is ``p = p_now + d``, ``R = Exp(dr) @ R_now`` (the simulator's convention).
2. **Workspace box.** The target position is clipped to ``[workspace_low, workspace_high]`` (base frame, metres)
   and the clip is logged. If the end effector is outside the box already, the clipped target is at most
   ``max_translation_m`` away from it, so the arm walks back into the box no faster than the step limit.
3. **Joint step limit** (after inverse kinematics): every joint target is kept within ``max_joint_step`` of the
   joint's measured position (the robot's joint units, degrees for LeRobot's arms), per control step.

Each limit counts what it clipped in :class:`SafetyEvents`. The gripper is binary (:class:`GripperMapping`).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Any, Dict, Tuple

import numpy as np

from .errors import BridgeInputError

__all__ = ["GripperMapping", "SafetyEvents", "SafetyLimits", "limit_joint_step", "safe_target_pose"]

log = logging.getLogger(__name__)


def _positive(name: str, v: float) -> float:
    if not (math.isfinite(v) and v > 0):
        raise BridgeInputError(name, f"must be finite and > 0, got {v}")
    return float(v)


@dataclass(frozen=True)
class SafetyLimits:
    """Per-control-step limits. ``max_joint_step``: robot joint units (degrees for LeRobot's arms) per joint;
    ``max_translation_m``: metres (norm of the end effector's step); ``max_rotation_rad``: radians (angle of its
    rotation); ``workspace_low`` / ``workspace_high``: the box (base frame, metres, x y z) the end effector's
    target is kept in. Construction validates every field (``BridgeInputError`` naming it)."""

    max_joint_step: float
    max_translation_m: float
    max_rotation_rad: float
    workspace_low: Tuple[float, float, float]
    workspace_high: Tuple[float, float, float]

    def __post_init__(self) -> None:
        _positive("max_joint_step", self.max_joint_step)
        _positive("max_translation_m", self.max_translation_m)
        _positive("max_rotation_rad", self.max_rotation_rad)
        lo = np.asarray(self.workspace_low, dtype=np.float64)
        hi = np.asarray(self.workspace_high, dtype=np.float64)
        if lo.shape != (3,) or hi.shape != (3,):
            raise BridgeInputError("workspace", f"needs 3 lower and 3 upper bounds, got {lo.shape} and {hi.shape}")
        if not (np.isfinite(lo).all() and np.isfinite(hi).all()):
            raise BridgeInputError("workspace", "bounds must be finite metres")
        bad = [axis for axis, a, b in zip("xyz", lo, hi) if not a < b]
        if bad:
            raise BridgeInputError("workspace", f"lower bound must be below the upper bound on {', '.join(bad)}")

    @property
    def low(self) -> np.ndarray:
        return np.asarray(self.workspace_low, dtype=np.float64)

    @property
    def high(self) -> np.ndarray:
        return np.asarray(self.workspace_high, dtype=np.float64)

    def as_dict(self) -> Dict[str, Any]:
        return {
            "max_joint_step": self.max_joint_step,
            "max_translation_m": self.max_translation_m,
            "max_rotation_rad": self.max_rotation_rad,
            "workspace_low": list(self.workspace_low),
            "workspace_high": list(self.workspace_high),
        }


@dataclass
class SafetyEvents:
    """How many control steps each limit clipped, how many holds were sent, and the largest inverse-kinematics
    position error seen (metres: the solved joints' end effector against the safe target)."""

    translation: int = 0
    rotation: int = 0
    workspace: int = 0
    joint_step: int = 0
    holds: int = 0
    max_ik_error_m: float = 0.0

    def as_dict(self) -> Dict[str, Any]:
        return {
            "translation_clipped": self.translation,
            "rotation_clipped": self.rotation,
            "workspace_clipped": self.workspace,
            "joint_step_clipped": self.joint_step,
            "holds": self.holds,
            "max_ik_error_m": round(self.max_ik_error_m, 6),
        }


def _so3_exp(w: np.ndarray) -> np.ndarray:
    theta = float(np.linalg.norm(w))
    x, y, z = w
    k = np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])
    if theta < 1e-12:
        return np.eye(3) + k
    k = k / theta
    return np.eye(3) + math.sin(theta) * k + (1.0 - math.cos(theta)) * (k @ k)


def safe_target_pose(
    ee_pose: Any, action: Any, limits: SafetyLimits, events: SafetyEvents, step: int = -1
) -> np.ndarray:
    """The end effector's target pose (4x4, base frame, metres) for a DELTA_EE ``action`` (7 values: dx dy dz in
    metres, drx dry drz a rotation vector in radians, both in the base frame, then the gripper) from ``ee_pose``,
    after the Cartesian step limit and the workspace box (module docstring); counts clips in ``events``."""
    a = np.asarray(action, dtype=np.float64).reshape(-1)
    if a.shape[0] != 7 or not np.isfinite(a).all():
        raise ValueError(f"action must be 7 finite values, got {a.tolist()}")
    T = np.asarray(ee_pose, dtype=np.float64)
    d, dr = a[:3].copy(), a[3:6].copy()
    n = float(np.linalg.norm(d))
    if n > limits.max_translation_m:
        d *= limits.max_translation_m / n
        events.translation += 1
        log.info("step %d: translation %.4f m clipped to %.4f m", step, n, limits.max_translation_m)
    r = float(np.linalg.norm(dr))
    if r > limits.max_rotation_rad:
        dr *= limits.max_rotation_rad / r
        events.rotation += 1
        log.info("step %d: rotation %.4f rad clipped to %.4f rad", step, r, limits.max_rotation_rad)
    p_now = T[:3, 3]
    wanted = p_now + d
    pos = np.clip(wanted, limits.low, limits.high)
    if not np.array_equal(pos, wanted):
        events.workspace += 1
        move = pos - p_now
        m = float(np.linalg.norm(move))
        if m > limits.max_translation_m:  # the arm is outside the box: back towards it at the step limit
            pos = p_now + move * (limits.max_translation_m / m)
        log.warning(
            "step %d: end-effector target %s m outside the workspace box %s..%s, clipped to %s",
            step,
            np.round(wanted, 4).tolist(),
            limits.workspace_low,
            limits.workspace_high,
            np.round(pos, 4).tolist(),
        )
    out = np.eye(4)
    out[:3, :3] = _so3_exp(dr) @ T[:3, :3]
    out[:3, 3] = pos
    return out


def limit_joint_step(q_now: Any, q_target: Any, max_step: float, events: SafetyEvents, step: int = -1) -> np.ndarray:
    """``q_target`` with every joint kept within ``max_step`` of ``q_now`` (robot joint units); counts a clip."""
    q0 = np.asarray(q_now, dtype=np.float64)
    q1 = np.asarray(q_target, dtype=np.float64)
    if q0.shape != q1.shape or not (np.isfinite(q0).all() and np.isfinite(q1).all()):
        raise ValueError(f"joint positions must be finite and of one shape, got {q0.tolist()} and {q1.tolist()}")
    dq = q1 - q0
    limited = np.clip(dq, -max_step, max_step)
    if not np.array_equal(limited, dq):
        events.joint_step += 1
        log.info("step %d: joint step %.4g clipped to %.4g per joint", step, float(np.abs(dq).max()), max_step)
    return q0 + limited


@dataclass(frozen=True)
class GripperMapping:
    """The robot's gripper joint against the service's binary gripper.

    ``key``: the robot's gripper feature (e.g. ``gripper.pos``); ``open_pos`` / ``closed_pos``: its position
    fully open / closed, in the robot's units (LeRobot's SO-arms: 0..100). The state sent to the service is
    ``(pos - open_pos) / (closed_pos - open_pos)`` clipped to [0, 1] (0 open, 1 closed); an action's gripper
    value ``>= 0.5`` commands ``closed_pos``, anything below ``open_pos``."""

    key: str
    open_pos: float
    closed_pos: float

    def __post_init__(self) -> None:
        for name, v in (("gripper_open", self.open_pos), ("gripper_closed", self.closed_pos)):
            if not math.isfinite(v):
                raise BridgeInputError(name, f"must be finite, got {v}")
        if self.open_pos == self.closed_pos:
            raise BridgeInputError("gripper_closed", f"must differ from gripper_open ({self.open_pos})")

    def state(self, pos: float) -> float:
        """The service's gripper state in [0, 1] of a measured position."""
        g = (float(pos) - self.open_pos) / (self.closed_pos - self.open_pos)
        return float(min(1.0, max(0.0, g)))

    def command(self, g: float) -> float:
        """The gripper position for an action's gripper value (binary: >= 0.5 closes)."""
        return self.closed_pos if float(g) >= 0.5 else self.open_pos
