"""The simulated Panda as a LeRobot ``Robot``: joint-space observations and actions, like a real arm.

Observations (``get_observation``), as LeRobot's arms report them:

* ``panda_joint1.pos`` ... ``panda_joint7.pos``: arm joint angles, DEGREES (the URDF's joint names and zeros);
* ``gripper.pos``: the fingers' opening, percent: 0 = closed, 100 = fully open (8 cm);
* ``wrist``: the wrist camera's RGB image, uint8 ``(H, W, 3)``;
* ``wrist_depth``: its depth map as LeRobot 0.7.1 gives a depth camera's (``<camera>_depth``, ``(H, W, 1)``
  uint16 millimetres along the optical axis, 0 = no reading), pixel-aligned with ``wrist``.

Actions (``send_action``): the same ``.pos`` keys as targets. The arm joints' targets (degrees, clipped to the
URDF's limits) are tracked by the simulator's position control, ramped from the current angles over two thirds of
``control_dt`` as the simulator's own DELTA_EE step does; the fingers go to ``gripper.pos`` percent open. Then the
physics advances ``control_dt`` simulated seconds. No Cartesian step happens here: the bridge's inverse
kinematics made the joint targets, as for a real arm.

``task_success()`` / ``task_failed()`` report the simulator task's outcome (a real robot has neither);
``instruction`` is the task's instruction once connected. The layout is ``config.task`` at ``config.seed``,
laid out on ``connect()``.
"""

from __future__ import annotations

import logging
from functools import cached_property
from typing import Any, Dict

import numpy as np
from lerobot.robots import Robot
from lerobot.utils.decorators import check_if_already_connected, check_if_not_connected

from .config_atlasvla_panda import AtlasvlaPandaConfig

__all__ = ["AtlasvlaPanda", "CAMERA", "GRIPPER", "JOINTS"]

log = logging.getLogger(__name__)

JOINTS = tuple(f"panda_joint{i}" for i in range(1, 8))
GRIPPER = "gripper"
CAMERA = "wrist"
FINGER_FORCE_N = 40.0  # the simulator's finger motor force and speed (PandaTabletopEnv._apply_gripper)
FINGER_SPEED_M_S = 0.3


class AtlasvlaPanda(Robot):
    """This project's pybullet Panda (``atlasvla_client.envs.pybullet.env.PandaTabletopEnv``) behind LeRobot's
    Robot API."""

    config_class = AtlasvlaPandaConfig
    name = "atlasvla_panda"
    supports_position_hold = True

    def __init__(self, config: AtlasvlaPandaConfig) -> None:
        super().__init__(config)
        self.config = config
        self._env: Any = None
        self._limits = np.zeros((len(JOINTS), 2))  # the arm joints' (lower, upper) limits, radians, from the URDF

    # -- features ---------------------------------------------------------------------------------

    @cached_property
    def observation_features(self) -> Dict[str, Any]:
        s = int(self.config.image_size)
        return {
            **{f"{j}.pos": float for j in JOINTS},
            f"{GRIPPER}.pos": float,
            CAMERA: (s, s, 3),
            f"{CAMERA}_depth": (s, s, 1),
        }

    @cached_property
    def action_features(self) -> Dict[str, Any]:
        return {**{f"{j}.pos": float for j in JOINTS}, f"{GRIPPER}.pos": float}

    @property
    def urdf_path(self) -> str:
        """The URDF for kinematics: ``config.urdf_path``, else pybullet_data's Panda (the simulator's own)."""
        if self.config.urdf_path:
            return str(self.config.urdf_path)
        from atlasvla_client.envs.lerobot.sim import panda_urdf_path

        return panda_urdf_path()

    # -- lifetime ---------------------------------------------------------------------------------

    @property
    def is_connected(self) -> bool:
        return self._env is not None

    @property
    def is_calibrated(self) -> bool:
        return True

    @check_if_already_connected
    def connect(self, calibrate: bool = True) -> None:
        """Build the simulator and lay out ``config.task`` at ``config.seed``."""
        from atlasvla_client.envs.pybullet.env import PandaTabletopEnv

        env = PandaTabletopEnv(
            self.config.task,
            image_size=int(self.config.image_size),
            fov_deg=float(self.config.fov_deg),
            control_dt=float(self.config.control_dt),
            on_slow_render="warn",
        )
        env.reset(int(self.config.seed))
        self._env = env
        self._limits = np.array([env.bullet.getJointInfo(env.robot, j)[8:10] for j in range(len(JOINTS))])
        log.info("%s connected: %s, seed %d: %r", self, self.config.task, self.config.seed, env.instruction)

    def calibrate(self) -> None:
        """Nothing to calibrate in simulation."""

    def configure(self) -> None:
        """Nothing to configure in simulation."""

    @check_if_not_connected
    def disconnect(self) -> None:
        self._env.close()
        self._env = None

    # -- observation and action -------------------------------------------------------------------

    @check_if_not_connected
    def get_observation(self) -> Dict[str, Any]:
        env = self._env
        q = np.rad2deg(env.joint_positions())
        rgb, depth = env.render_wrist()
        depth_mm = np.clip(np.round(np.asarray(depth, dtype=np.float64) * 1000.0), 0, 65535).astype(np.uint16)
        obs: Dict[str, Any] = {f"{j}.pos": float(v) for j, v in zip(JOINTS, q)}
        obs[f"{GRIPPER}.pos"] = 100.0 * (1.0 - env.gripper_state())
        obs[CAMERA] = rgb
        obs[f"{CAMERA}_depth"] = depth_mm[..., None]
        return obs

    @check_if_not_connected
    def send_action(self, action: Dict[str, Any]) -> Dict[str, Any]:
        """Track the joint targets for ``control_dt`` simulated seconds; returns the targets applied (clipped)."""
        missing = [k for k in self.action_features if k not in action]
        if missing:
            raise ValueError(f"{self}: action lacks {missing}")
        q_deg = np.array([float(action[f"{j}.pos"]) for j in JOINTS])
        grip = float(action[f"{GRIPPER}.pos"])
        if not (np.isfinite(q_deg).all() and np.isfinite(grip)):
            raise ValueError(f"{self}: non-finite action {action}")
        env = self._env
        q1 = np.clip(np.deg2rad(q_deg), self._limits[:, 0], self._limits[:, 1])
        grip = float(np.clip(grip, 0.0, 100.0))
        self._drive(q1, grip)
        out = {f"{j}.pos": float(v) for j, v in zip(JOINTS, np.rad2deg(q1))}
        out[f"{GRIPPER}.pos"] = grip
        env.step_count += 1
        if env.task is not None:
            env.task.update(env)
        return out

    def _drive(self, q1: np.ndarray, grip_percent: float) -> None:
        """The simulator's arm controller (``PandaTabletopEnv.apply_arm``, position control) ramped from the
        current angles to ``q1`` as its DELTA_EE step does; the fingers to ``grip_percent`` open."""
        from atlasvla_client.envs.pybullet.env import FINGER_JOINTS, FINGER_MAX

        env = self._env
        P = env.bullet
        finger = FINGER_MAX * grip_percent / 100.0
        for f in FINGER_JOINTS:
            P.setJointMotorControl2(
                env.robot,
                f,
                P.POSITION_CONTROL,
                targetPosition=finger,
                force=FINGER_FORCE_N,
                maxVelocity=FINGER_SPEED_M_S,
            )
        q0 = env.joint_positions()
        ramp = max(1, int(env.substeps * 2 / 3))
        for i in range(env.substeps):
            alpha = min(1.0, (i + 1) / ramp)
            env.apply_arm(q0 + alpha * (q1 - q0))
            P.stepSimulation()

    # -- what a simulator knows and a real arm does not -------------------------------------------

    @property
    def instruction(self) -> str:
        """The task's instruction (after ``connect``; empty before)."""
        return "" if self._env is None else str(self._env.instruction)

    @check_if_not_connected
    def task_success(self) -> bool:
        return bool(self._env.success())

    @check_if_not_connected
    def task_failed(self) -> bool:
        return bool(self._env.task is not None and self._env.task.failed(self._env))
