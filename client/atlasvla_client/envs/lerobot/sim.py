"""The simulated Panda's files for the bridge: its URDF (pybullet_data's) and its wrist camera's calibration.

The simulated LeRobot robot (``--robot.type=atlasvla_panda``, the ``lerobot_robot_atlasvla_panda`` plugin) runs this
project's pybullet :class:`~atlasvla_client.envs.pybullet.env.PandaTabletopEnv`;
the calibration written here is that env's own
camera intrinsics (from its vertical field of view and image size) and hand-to-camera transform, for the URDF link
``panda_grasptarget``, the env's end-effector frame. Needs the client's ``sim`` extra (pybullet).
"""

from __future__ import annotations

import os
from typing import Tuple

from .calibration import CameraCalibration, write_calibration

__all__ = [
    "SIM_CAMERA",
    "SIM_EE_FRAME",
    "panda_urdf_path",
    "sim_calibration",
    "sim_workspace",
    "write_sim_calibration",
]

#: The simulated robot's wrist camera key.
SIM_CAMERA = "wrist"
#: The URDF link of the simulator's end-effector frame (between the fingertips, ``EE_LINK``).
SIM_EE_FRAME = "panda_grasptarget"


def panda_urdf_path() -> str:
    """pybullet_data's ``franka_panda/panda.urdf``, the URDF the simulator loads (found at run time)."""
    import pybullet_data

    return os.path.join(pybullet_data.getDataPath(), "franka_panda", "panda.urdf")


def sim_workspace() -> Tuple[Tuple[float, ...], Tuple[float, ...]]:
    """The simulator's own end-effector box (base frame, metres): ``(low xyz, high xyz)``."""
    from atlasvla_client.envs.pybullet.env import WORKSPACE_HIGH, WORKSPACE_LOW

    return tuple(float(v) for v in WORKSPACE_LOW), tuple(float(v) for v in WORKSPACE_HIGH)


def sim_calibration(image_size: int = 128, fov_deg: float = 60.0) -> CameraCalibration:
    """The simulator's wrist camera at ``image_size`` pixels square and ``fov_deg`` vertical field of view."""
    from atlasvla_client.envs.pybullet.env import PandaTabletopEnv

    with PandaTabletopEnv(image_size=int(image_size), fov_deg=float(fov_deg), render_wrist=False) as env:
        return CameraCalibration(
            camera=SIM_CAMERA,
            ee_frame=SIM_EE_FRAME,
            intrinsics=env.intrinsics,
            hand_to_camera=env.hand_to_camera,
            note=f"atlasvla_panda simulator wrist camera, {image_size}x{image_size} px, vertical fov {fov_deg} deg",
        )


def write_sim_calibration(path: str, image_size: int = 128, fov_deg: float = 60.0) -> CameraCalibration:
    """Write :func:`sim_calibration` to ``path``; returns what was written."""
    cal = sim_calibration(image_size, fov_deg)
    return write_calibration(path, cal.camera, cal.ee_frame, cal.intrinsics, cal.hand_to_camera, cal.note)
