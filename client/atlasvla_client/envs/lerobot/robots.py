"""A LeRobot ``Robot`` from ``--robot.*`` options, made by LeRobot itself (imports lerobot: the LeRobot venv only).

:func:`make_robot` parses the ``--robot.type=... --robot.<field>=...`` options with draccus exactly as LeRobot's
own commands do (``lerobot-record``, ``lerobot-calibrate``), after registering what they register: LeRobot's
shipped robots and cameras, and third-party plugins (``register_third_party_plugins``: installed distributions
named ``lerobot_robot_*``, e.g. the simulated ``atlasvla_panda``). Then ``make_robot_from_config`` builds the
robot, not connected.
"""

# no `from __future__ import annotations`: draccus reads the dataclass's annotations as types
from dataclasses import dataclass
from typing import Any, List, Sequence

import draccus
from lerobot.cameras.opencv import OpenCVCameraConfig  # noqa: F401  (registers --robot.cameras type opencv)
from lerobot.cameras.realsense import RealSenseCameraConfig  # noqa: F401  (type intelrealsense)
from lerobot.cameras.zmq import ZMQCameraConfig  # noqa: F401  (type zmq)
from lerobot.robots import (  # noqa: F401  (the arm types lerobot-record registers; not its gym `sim` robot)
    Robot,
    RobotConfig,
    bi_openarm_follower,
    bi_rebot_b601_follower,
    bi_so_follower,
    bi_yam_follower,
    earthrover_mini_plus,
    hope_jr,
    koch_follower,
    lekiwi,
    make_robot_from_config,
    omx_follower,
    openarm_follower,
    rebot_b601_follower,
    so_follower,
    yam_follower,
)
from lerobot.utils.import_utils import register_third_party_plugins

from .errors import BridgeInputError

__all__ = ["known_robot_types", "make_robot"]


@dataclass
class _RobotArgs:
    robot: RobotConfig


def known_robot_types() -> List[str]:
    """The ``--robot.type`` values registered (LeRobot's and installed plugins')."""
    register_third_party_plugins()
    return sorted(RobotConfig.get_known_choices())


def make_robot(robot_args: Sequence[str]) -> Any:
    """The robot of ``--robot.*`` options (not connected). ``BridgeInputError`` without ``--robot.type``, or when
    the robot's driver (a LeRobot extra, e.g. ``feetech``) is not installed."""
    args = list(robot_args)
    if not any(a.startswith("--robot.type") for a in args):
        raise BridgeInputError("robot.type", f"missing: give --robot.type=NAME, one of {known_robot_types()}")
    register_third_party_plugins()
    cfg = draccus.parse(config_class=_RobotArgs, args=args)
    try:
        robot = make_robot_from_config(cfg.robot)
    except ImportError as exc:  # the robot's driver is an extra of LeRobot's that is not installed
        raise BridgeInputError("robot.type", f"{cfg.robot.type!r} cannot be made here: {exc}") from exc
    if not isinstance(robot, Robot):
        raise BridgeInputError("robot.type", f"{cfg.robot.type!r} made a {type(robot).__name__}, not a Robot")
    return robot
