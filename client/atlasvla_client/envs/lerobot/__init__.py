"""LeRobot robots through the policy service (its own venv: ``make lerobot-venv``, LeRobot 0.7.1 needs Python 3.12).

Modules: :mod:`.calibration` (the wrist camera's calibration file: intrinsics and T_h2e), :mod:`.kinematics` (URDF
joint checks; forward / inverse kinematics with LeRobot's ``RobotKinematics``), :mod:`.safety` (per-step joint and
Cartesian limits, the workspace box, the gripper mapping), :mod:`.bridge` (the env adapter of the shared closed
loop, the step deadline and the hold on a lost service), :mod:`.robots` (a robot from ``--robot.*`` options by
LeRobot's factory), :mod:`.sim` (the simulated Panda's URDF and calibration), :mod:`.dataset` (LeRobotDataset in
and out, recording), :mod:`.remote` (a LeRobot remote-inference front end: ``lerobot-rollout
--inference.type=remote`` through the service), :mod:`.cli` (``python -m atlasvla_client.envs.lerobot run | check |
sim-calibration | remote | export-dataset | import-dataset``); docs/lerobot.md.

Importing this package, or any module but :mod:`.robots`, imports neither lerobot nor torch: LeRobot (and with it
torch) is imported when a robot is made or kinematics are solved.
"""

from __future__ import annotations

from typing import Dict

from atlasvla_client._lazy import lazy_exports

_EXPORTS: Dict[str, str] = {
    "BridgeInputError": "errors",
    "ServerLostError": "errors",
    "CameraCalibration": "calibration",
    "load_calibration": "calibration",
    "parse_calibration": "calibration",
    "write_calibration": "calibration",
    "ArmKinematics": "kinematics",
    "check_urdf_joints": "kinematics",
    "read_urdf": "kinematics",
    "GripperMapping": "safety",
    "SafetyLimits": "safety",
    "DeadlineClient": "bridge",
    "LeRobotArmEnv": "bridge",
    "LeRobotEpisodeResult": "bridge",
    "inspect_robot": "bridge",
    "run_lerobot_episode": "bridge",
}

__all__ = sorted(_EXPORTS)


__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS, globals())
