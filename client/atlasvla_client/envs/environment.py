"""What the closed loop needs of a simulator or a robot: one typed contract (`Environment`), which the pybullet
Panda (`atlasvla_client.envs.pybullet`), LIBERO (`atlasvla_client.envs.libero`) and the LeRobot bridge implement and
:func:`atlasvla_client.envs.closed_loop.drive_episode` takes.

An environment is reset by its owner (each has its own notion of a layout or an initial state), then stepped::

    obs = env.step(action)      # action: float [7] DELTA_EE (dx dy dz metres, drx dry drz rotation vector,
                                # base frame; gripper 0 open / 1 closed), as ServerInfo.action_space says

Every observation (`EnvObservation`) holds, in the service's conventions (README, proto/atlasvla/v1/policy.proto):

- ``rgb``      uint8 [H, W, 3], the wrist camera, H x W = ``intrinsics`` height x width
- ``depth``    float32 [H, W] metres along the optical axis, 0 where unknown; or None: the server estimates depth
- ``ee_pose``  float [4, 4] end-effector pose in the robot base frame, rigid, metres
- ``gripper``  float in [0, 1], 0 open
- ``joints``   float [n] joint positions, radians (informational: sent as ``joint_positions``)
- ``success``  bool, the task's success (False where the environment cannot tell, e.g. a real arm)

and an environment exposes the episode's constants: ``instruction`` (str), ``intrinsics``
(:class:`~atlasvla_client.camera.CameraIntrinsics` of the wrist frames) and ``hand_to_camera`` (T_h2e, float
[4, 4]: the camera pose, OpenCV axes, in the end-effector frame), so that ``ee_pose @ hand_to_camera`` is the
camera in the base frame. docs/environments.md says how to add one.
"""

from __future__ import annotations

from typing import Any, Dict, Optional, Protocol, runtime_checkable

import numpy as np

from atlasvla_client.camera import CameraIntrinsics

__all__ = ["EnvObservation", "Environment", "OBSERVATION_KEYS", "check_observation"]

EnvObservation = Dict[str, Any]  # the keys of OBSERVATION_KEYS; an environment may add its own
OBSERVATION_KEYS = ("rgb", "depth", "ee_pose", "gripper", "joints", "success")


@runtime_checkable
class Environment(Protocol):
    """A simulator or robot the closed loop drives (see the module docstring for units and frames)."""

    @property
    def instruction(self) -> str: ...

    @property
    def intrinsics(self) -> CameraIntrinsics: ...

    @property
    def hand_to_camera(self) -> np.ndarray: ...

    def step(self, action: np.ndarray) -> EnvObservation: ...


def check_observation(obs: EnvObservation, intrinsics: Optional[CameraIntrinsics] = None) -> None:
    """ValueError naming the first key of `obs` that breaks the contract: missing, or of the wrong shape or type."""
    missing = [k for k in OBSERVATION_KEYS if k not in obs]
    if missing:
        raise ValueError(f"observation: missing {missing} (has {sorted(obs)})")
    rgb = np.asarray(obs["rgb"])
    if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ValueError(f"observation rgb: uint8 [H, W, 3] expected, got {rgb.dtype} {list(rgb.shape)}")
    if intrinsics is not None and rgb.shape[:2] != (intrinsics.height, intrinsics.width):
        size = (intrinsics.height, intrinsics.width)
        raise ValueError(f"observation rgb: {rgb.shape[:2]} pixels, the intrinsics say {size}")
    if obs["depth"] is not None and np.asarray(obs["depth"]).shape != rgb.shape[:2]:
        raise ValueError(f"observation depth: {list(np.asarray(obs['depth']).shape)}, rgb is {list(rgb.shape[:2])}")
    pose = np.asarray(obs["ee_pose"], dtype=np.float64)
    if pose.shape != (4, 4) or not np.isfinite(pose).all():
        raise ValueError(f"observation ee_pose: a finite 4x4 expected, got {list(pose.shape)}")
    if not 0.0 <= float(obs["gripper"]) <= 1.0:
        raise ValueError(f"observation gripper: in [0, 1] expected, got {obs['gripper']}")
