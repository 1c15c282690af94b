"""Run in the LeRobot venv by tests/lerobot/test_lerobot_venv.py; prints one JSON document.

python tests/lerobot/lerobot_probe.py kinematics   # LeRobot's RobotKinematics on the Panda URDF against pybullet
python tests/lerobot/lerobot_probe.py robot        # the simulated Panda made by LeRobot's own factory
"""

from __future__ import annotations

import json
import sys
from typing import Any, Dict

import numpy as np


def kinematics(seed: int = 0, configurations: int = 20) -> Dict[str, Any]:
    """Forward kinematics of random joint configurations against pybullet's ``panda_grasptarget`` link pose, and
    inverse kinematics to targets 1-4 cm / up to 0.1 rad away, checked by pybullet's pose at the solution."""
    from atlasvla_client.envs.lerobot.kinematics import ArmKinematics
    from atlasvla_client.envs.lerobot.sim import SIM_EE_FRAME, panda_urdf_path
    from atlasvla_client.envs.pybullet.env import HOME_JOINTS, PandaTabletopEnv
    from atlasvla_client.envs.pybullet.geometry import so3_exp, so3_log

    joints = [f"panda_joint{i}" for i in range(1, 8)]
    kin = ArmKinematics(panda_urdf_path(), SIM_EE_FRAME, joints, units="deg")
    rng = np.random.default_rng(seed)
    fk_pos, fk_rot, ik_pos, ik_rot = [], [], [], []
    with PandaTabletopEnv("pick-place", image_size=32, render_wrist=False) as env:
        env.reset(0)
        for _ in range(configurations):
            q = np.asarray(HOME_JOINTS) + rng.uniform(-0.4, 0.4, 7)
            env.set_joint_positions(q)
            T_pb = env.ee_pose()
            T = kin.fk(np.rad2deg(q))
            fk_pos.append(float(np.linalg.norm(T[:3, 3] - T_pb[:3, 3])))
            fk_rot.append(float(np.linalg.norm(so3_log(T[:3, :3] @ T_pb[:3, :3].T))))
            target = T_pb.copy()
            d = rng.normal(size=3)
            target[:3, 3] += d / np.linalg.norm(d) * rng.uniform(0.01, 0.04)
            target[:3, :3] = so3_exp(rng.uniform(-0.06, 0.06, 3)) @ target[:3, :3]
            q_ik, _ = kin.ik(np.rad2deg(q), target)
            env.set_joint_positions(np.deg2rad(q_ik))
            T_at = env.ee_pose()
            ik_pos.append(float(np.linalg.norm(T_at[:3, 3] - target[:3, 3])))
            ik_rot.append(float(np.linalg.norm(so3_log(T_at[:3, :3] @ target[:3, :3].T))))
    return {
        "configurations": configurations,
        "fk_max_position_error_m": max(fk_pos),
        "fk_max_rotation_error_rad": max(fk_rot),
        "ik_max_position_error_m": max(ik_pos),
        "ik_max_rotation_error_rad": max(ik_rot),
    }


def robot() -> Dict[str, Any]:
    """``--robot.type=atlasvla_panda`` through LeRobot's draccus parsing, plugin discovery and
    ``make_robot_from_config``; what it reports, and that a hold (its own joint readings) keeps it still."""
    from atlasvla_client.envs.lerobot.robots import known_robot_types, make_robot

    r = make_robot(["--robot.type=atlasvla_panda", "--robot.seed=100001", "--robot.image_size=64"])
    features = {k: (list(v) if isinstance(v, tuple) else v.__name__) for k, v in r.observation_features.items()}
    r.connect()
    try:
        obs = r.get_observation()
        hold = {k: obs[k] for k in r.action_features}
        for _ in range(3):
            r.send_action(hold)
        after = r.get_observation()
        moved = max(abs(after[k] - obs[k]) for k in r.action_features if k != "gripper.pos")
        out = {
            "class": f"{type(r).__module__}.{type(r).__name__}",
            "type": r.config.type,
            "seed": r.config.seed,
            "known_types": known_robot_types(),
            "observation_features": features,
            "action_features": sorted(r.action_features),
            "wrist": [str(obs["wrist"].dtype), list(obs["wrist"].shape)],
            "wrist_depth": [str(obs["wrist_depth"].dtype), list(obs["wrist_depth"].shape)],
            "depth_mm_range": [int(obs["wrist_depth"].min()), int(obs["wrist_depth"].max())],
            "gripper_pos": obs["gripper.pos"],
            "hold_max_joint_motion_deg": float(moved),
            "instruction": r.instruction,
            "supports_position_hold": bool(r.supports_position_hold),
            "urdf_path": r.urdf_path,
        }
    finally:
        r.disconnect()
    return out


if __name__ == "__main__":
    what = sys.argv[1]
    doc = {"kinematics": kinematics, "robot": robot}[what]()
    print(json.dumps(doc))
