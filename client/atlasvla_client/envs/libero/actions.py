"""DELTA_EE actions of the policy service -> LIBERO's normalised OSC_POSE actions (pure numpy).

The service's ``ACTION_MODE_DELTA_EE`` action is ``[dx, dy, dz, drx, dry, drz, gripper]``: a translation in
metres and a rotation vector in radians, both in the robot BASE frame (``R' = Exp(dr) R``), and a gripper
command (0 open, 1 close). LIBERO drives the Panda with robosuite's ``OSC_POSE`` controller in delta mode:
its 7 inputs lie in ``[-1, 1]``; an input ``a`` sets the controller's goal ``a * output_max`` away from the
current end-effector pose (position in the world frame, rotation ``Exp(a_rot * output_max_rot) R`` in the
world frame) and the impedance controller moves towards that goal for one control step. The goal is re-set
from the current pose at every step, so the hand covers only a fraction of ``a * output_max`` per step.
The mapping is, per step::

    a_pos  = R_wb @ dp / (output_max_pos * f_pos)       f = kp T / (kd + kp T / 2)
    a_rot  = R_wb @ dr / (output_max_rot * f_rot)       (kp, kd of the translational / rotational loop)
    a_grip = -1 if gripper < 0.5 else +1                (robosuite: -1 opens, +1 closes)
    a = clip(a, -1, 1)

``R_wb`` turns base-frame vectors into the world frame the controller works in (a rotation vector turns
like a vector: ``Exp(R dr R^T) = R Exp(dr) R^T``). ``output_max``, ``kp``, ``kd`` and the control period
``T`` are read from the controller and the env, not hard-coded. ``f`` is the steady-state share of the
goal offset ``d`` that a critically damped PD loop covers in one period when its goal is re-set ``d``
ahead every period (constant velocity ``v`` with ``kp (d - v T / 2) = kd v``); with LIBERO's kp = 150,
damping ratio 1 (kd = 24.5) and T = 0.05 s, f = 0.265: 0.0133 m and 0.133 rad per step per unit input.

Limits per step: the clip bounds a step at ``output_max * f`` per axis (:attr:`OscPoseMapping.max_translation`,
:attr:`OscPoseMapping.max_rotation`); larger commands are clipped per axis, so the direction of a large
diagonal command bends towards the diagonal. The hand follows with a lag: it starts slower than
commanded and coasts after the commands stop (a few millimetres; rotations longer, over ~5 steps).
Near the rotation limit the wrist's torque limits bind and the hand turns less than commanded.
docs/libero.md has the measured response.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np

__all__ = ["GRIPPER_THRESHOLD", "OscPoseMapping", "step_fraction"]

#: Gripper commands at or above this close the gripper, below it open it.
GRIPPER_THRESHOLD = 0.5


def _three(x: Any, name: str) -> np.ndarray:
    a = np.asarray(x, dtype=np.float64).reshape(-1)
    if a.size == 1:
        a = np.repeat(a, 3)
    if a.size != 3 or not np.all(np.isfinite(a)) or np.any(a <= 0):
        raise ValueError(f"{name} must be 3 positive finite values, got {x!r}")
    return a


@dataclass(frozen=True)
class OscPoseMapping:
    """Maps a DELTA_EE action (base frame) to a normalised OSC_POSE action (world frame, ``[-1, 1]``).

    Attributes:
        output_max_pos: metres of goal offset per unit input, per world axis (controller ``output_max[:3]``).
        output_max_rot: radians of goal offset per unit input, per world axis (``output_max[3:6]``).
        fraction_pos: share of the translational goal offset covered in one control step.
        fraction_rot: share of the rotational goal offset covered in one control step.
        base_rotation: ``R_wb``, the base frame's orientation in the world frame (3x3).
    """

    output_max_pos: np.ndarray
    output_max_rot: np.ndarray
    fraction_pos: float
    fraction_rot: float
    base_rotation: np.ndarray

    @classmethod
    def from_controller(cls, controller: Any, control_timestep: float, base_rotation: Any) -> "OscPoseMapping":
        """Read ``output_max``, ``kp`` and ``kd`` from a robosuite ``OperationalSpaceController`` in delta
        mode (``OSC_POSE``); ``control_timestep`` is the env's seconds per control step."""
        if not getattr(controller, "use_delta", True):
            raise ValueError("the OSC controller is in absolute mode; the mapping needs delta mode")
        out = np.asarray(controller.output_max, dtype=np.float64).reshape(-1)
        if out.size != 6:
            raise ValueError(f"expected an OSC_POSE controller with 6 outputs, got output_max {out.tolist()}")
        kp = np.asarray(controller.kp, dtype=np.float64).reshape(-1)
        kd = np.asarray(controller.kd, dtype=np.float64).reshape(-1)
        if kp.size != 6 or kd.size != 6:
            raise ValueError(f"expected 6 gains kp, kd of an OSC_POSE controller, got {kp.tolist()}, {kd.tolist()}")
        return cls(
            output_max_pos=_three(out[:3], "output_max_pos"),
            output_max_rot=_three(out[3:6], "output_max_rot"),
            fraction_pos=step_fraction(float(kp[:3].mean()), float(kd[:3].mean()), control_timestep),
            fraction_rot=step_fraction(float(kp[3:].mean()), float(kd[3:].mean()), control_timestep),
            base_rotation=np.asarray(base_rotation, dtype=np.float64).reshape(3, 3),
        )

    @property
    def max_translation(self) -> np.ndarray:
        """Largest translation per step and world axis, metres (an input of 1)."""
        return self.output_max_pos * self.fraction_pos

    @property
    def max_rotation(self) -> np.ndarray:
        """Largest rotation per step and world axis, radians (an input of 1)."""
        return self.output_max_rot * self.fraction_rot

    def to_osc(self, action: Sequence[float] | np.ndarray) -> np.ndarray:
        """The OSC_POSE input (float64 ``[7]`` in ``[-1, 1]``) for one DELTA_EE ``action`` ``[7]``."""
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        if a.shape[0] != 7 or not np.all(np.isfinite(a)):
            raise ValueError(f"a DELTA_EE action is 7 finite values, got {action!r}")
        R = self.base_rotation
        out = np.empty(7)
        out[:3] = (R @ a[:3]) / self.max_translation
        out[3:6] = (R @ a[3:6]) / self.max_rotation
        out[6] = 1.0 if a[6] >= GRIPPER_THRESHOLD else -1.0
        return np.clip(out, -1.0, 1.0)

    def from_osc(self, osc_action: Sequence[float] | np.ndarray) -> np.ndarray:
        """The DELTA_EE action whose mapping is ``osc_action`` (inside the clip range): converts LIBERO's
        recorded normalised actions into the service's units. Gripper: ``> 0`` -> 1 (close), else 0."""
        a = np.asarray(osc_action, dtype=np.float64).reshape(-1)
        if a.shape[0] != 7 or not np.all(np.isfinite(a)):
            raise ValueError(f"an OSC_POSE action is 7 finite values, got {osc_action!r}")
        Rt = self.base_rotation.T
        out = np.empty(7)
        out[:3] = Rt @ (np.clip(a[:3], -1, 1) * self.max_translation)
        out[3:6] = Rt @ (np.clip(a[3:6], -1, 1) * self.max_rotation)
        out[6] = 1.0 if a[6] > 0 else 0.0
        return out


def step_fraction(kp: float, kd: float, period: float) -> float:
    """Share of a goal offset ``d`` a PD loop (unit mass, gains ``kp``, ``kd``) covers per ``period`` in
    steady state when the goal is re-set ``d`` ahead every period: ``kp T / (kd + kp T / 2)``."""
    if not (kp > 0 and kd >= 0 and period > 0 and math.isfinite(kp * kd * period)):
        raise ValueError(f"need kp > 0, kd >= 0, period > 0; got {kp}, {kd}, {period}")
    return float(kp * period / (kd + kp * period / 2.0))
