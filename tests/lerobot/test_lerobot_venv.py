"""The bridge inside the LeRobot venv (subprocesses; see conftest.py): LeRobot's kinematics on the Panda URDF
against pybullet, the simulated Panda through LeRobot's own factory, bad inputs refused by the real command before
the robot moves, the hold on a missed step deadline against a real ``atlasvla serve``, and closed-loop pick-place
on held-out layouts through that server with the bundled checkpoint."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path
from typing import Callable, Dict, List

import pytest

from tests.lerobot.conftest import ROOT, lerobot_env
from tests.tooling import ServeProcess, free_port

PROBE = ROOT / "tests" / "lerobot" / "lerobot_probe.py"
SIM = ["--robot.type=atlasvla_panda"]
SIM_WORKSPACE = ["--workspace", "0.2", "-0.5", "0.012", "0.8", "0.5", "0.65"]  # the simulator's own box
#: held-out pick-place layouts: `atlasvla eval` numbers evaluation layouts from seed 100000 (training/evaluate.py)
HELD_OUT = [100000, 100001, 100002, 100003, 100004]

Run = Callable[..., subprocess.CompletedProcess]


def _probe(python: str, what: str, tmp: Path) -> Dict:
    proc = subprocess.run(
        [python, str(PROBE), what],
        capture_output=True,
        text=True,
        env=lerobot_env(tmp),
        stdin=subprocess.DEVNULL,
        timeout=600,
        cwd=ROOT,
    )
    if proc.returncode != 0:
        pytest.fail(f"{PROBE.name} {what} exited {proc.returncode}:\n{proc.stderr[-3000:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


@pytest.fixture(scope="module")
def sim_calibration(run_lerobot: Run, tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("lerobot-cal") / "atlasvla_panda.json"
    run_lerobot("sim-calibration", "--out", str(path))
    return path


def test_importing_the_bridge_and_its_commands_imports_neither_lerobot_nor_torch(lerobot_python: str):
    modules = ("bridge", "cli", "remote", "dataset", "calibrate", "options")
    code = (
        f"import sys, atlasvla_client\nfor m in {modules!r}: __import__('atlasvla_client.envs.lerobot.' + m)\n"
        "print(sorted(m for m in ('lerobot', 'torch', 'placo', 'draccus', 'zenoh', 'msgpack') if m in sys.modules))"
    )
    proc = subprocess.run(
        [lerobot_python, "-c", code], capture_output=True, text=True, env=lerobot_env(), timeout=120, check=True
    )
    assert proc.stdout.strip() == "[]"


def test_lerobots_kinematics_on_the_panda_urdf_match_pybullets_link_pose(lerobot_python: str, tmp_path: Path):
    doc = _probe(lerobot_python, "kinematics", tmp_path)
    assert doc["configurations"] == 20
    assert doc["fk_max_position_error_m"] < 1e-4 and doc["fk_max_rotation_error_rad"] < 1e-3
    # inverse kinematics to targets 1-4 cm and up to 0.1 rad away, checked by pybullet at the solution
    assert doc["ik_max_position_error_m"] < 3e-3 and doc["ik_max_rotation_error_rad"] < 1e-2


def test_the_simulated_panda_comes_from_lerobots_factory_as_a_joint_space_arm(lerobot_python: str, tmp_path: Path):
    doc = _probe(lerobot_python, "robot", tmp_path)
    assert doc["class"] == "lerobot_robot_atlasvla_panda.atlasvla_panda.AtlasvlaPanda"
    assert doc["type"] == "atlasvla_panda" and doc["seed"] == 100001
    assert "atlasvla_panda" in doc["known_types"] and "so101_follower" in doc["known_types"]
    joints = [f"panda_joint{i}.pos" for i in range(1, 8)]
    assert doc["action_features"] == sorted([*joints, "gripper.pos"])
    assert doc["observation_features"] == {
        **{j: "float" for j in joints},
        "gripper.pos": "float",
        "wrist": [64, 64, 3],
        "wrist_depth": [64, 64, 1],  # LeRobot 0.7.1's depth map: <camera>_depth, (H, W, 1)
    }
    assert doc["wrist"] == ["uint8", [64, 64, 3]] and doc["wrist_depth"] == ["uint16", [64, 64, 1]]
    assert 10 < doc["depth_mm_range"][0] < doc["depth_mm_range"][1] < 3000  # millimetres, from the wrist
    assert doc["gripper_pos"] == pytest.approx(100.0)  # open
    assert doc["hold_max_joint_motion_deg"] < 0.1  # its own readings sent back: it stays put
    assert doc["supports_position_hold"] and doc["urdf_path"].endswith("franka_panda/panda.urdf")
    assert doc["instruction"].startswith("put the ")


def test_check_accepts_the_simulated_panda_with_its_calibration_and_urdf(run_lerobot: Run, sim_calibration: Path):
    proc = run_lerobot("check", *SIM, "--calibration", str(sim_calibration), *SIM_WORKSPACE)
    doc = json.loads(proc.stdout.strip().splitlines()[-1])
    assert doc["check"] == "ok" and doc["camera"] == "wrist" and doc["depth"] == "wrist_depth"
    assert doc["joints"] == [f"panda_joint{i}" for i in range(1, 8)] and doc["ee_frame"] == "panda_grasptarget"


def test_run_refuses_a_robot_without_the_calibrations_camera_before_connecting_anything(
    run_lerobot: Run, sim_calibration: Path, tmp_path: Path
):
    doc = json.loads(sim_calibration.read_text())
    doc["camera"] = "front"
    cal = tmp_path / "front.json"
    cal.write_text(json.dumps(doc))
    nobody = f"127.0.0.1:{free_port()}"  # refused before the service is asked
    proc = run_lerobot("run", *SIM, "--calibration", str(cal), *SIM_WORKSPACE, "--target", nobody, expect=2)
    assert "camera: the robot has no camera 'front'; its cameras: ['wrist']" in proc.stderr
    assert "no action was sent" in proc.stderr and proc.stdout == ""


def test_run_refuses_a_urdf_whose_joints_are_not_the_robots(run_lerobot: Run, sim_calibration: Path, tmp_path: Path):
    from atlasvla_client.envs.lerobot.sim import panda_urdf_path  # this environment's pybullet_data: same URDF

    urdf = tmp_path / "panda_renamed.urdf"
    urdf.write_text(Path(panda_urdf_path()).read_text().replace('"panda_joint7"', '"wrist_roll"'))
    args = ["--calibration", str(sim_calibration), *SIM_WORKSPACE, "--urdf", str(urdf)]
    proc = run_lerobot("run", *SIM, *args, "--target", f"127.0.0.1:{free_port()}", expect=2)
    assert "joints: the robot's joints ['panda_joint7'] are not movable joints" in proc.stderr
    assert "the chain's joints ['wrist_roll'] are not among the robot's joints" in proc.stderr
    bad = tmp_path / "bad.json"
    bad.write_text(sim_calibration.read_text().replace('"version": 1', '"version": "1"'))
    proc = run_lerobot("check", *SIM, "--calibration", str(bad), *SIM_WORKSPACE, expect=2)
    assert "calibration (" in proc.stderr and ".version: must be 1" in proc.stderr


def test_the_arm_holds_when_the_service_misses_the_step_deadline(
    run_lerobot: Run, sim_calibration: Path, server: ServeProcess, tmp_path: Path
):
    out = tmp_path / "lost.json"
    args = ["--calibration", str(sim_calibration), *SIM_WORKSPACE, "--target", server.target, "--fps", "0"]
    proc = run_lerobot("run", *SIM, *args, "--step-deadline", "0.001", "--json", str(out), expect=3)
    doc = json.loads(out.read_text())
    assert "service lost at step 0" in doc["server_lost"] and "DEADLINE_EXCEEDED" in doc["server_lost"]
    assert doc["steps"] == 0 and doc["safety"]["holds"] == 1 and doc["episode_id"]  # held; no policy action
    assert "held the arm at its measured joint positions" in proc.stderr


@pytest.mark.slow
def test_the_simulated_panda_picks_and_places_on_held_out_layouts_through_the_service(
    run_lerobot: Run, sim_calibration: Path, server: ServeProcess, tmp_path: Path
):
    results: List[Dict] = []
    for seed in HELD_OUT:
        out = tmp_path / f"episode-{seed}.json"
        run_lerobot(
            "run",
            *SIM,
            f"--robot.seed={seed}",
            "--calibration",
            str(sim_calibration),
            *SIM_WORKSPACE,
            "--target",
            server.target,
            "--fps",
            "0",
            "--seed",
            str(seed),
            "--json",
            str(out),
        )
        results.append(json.loads(out.read_text()))
    for r in results:
        assert r["server_lost"] is None and r["robot"] == "atlasvla_panda"
        assert r["steps"] <= 150 and (r["success"] or r["steps"] == 150 or r["failed_early"])
        assert r["inferences"] >= 1 and r["latency_ms"]["p50_ms"] > 0
        assert r["safety"]["holds"] == 0 and r["safety"]["max_ik_error_m"] < 0.005
    k = sum(r["success"] for r in results)
    wall = [r["wall_s"] for r in results]
    print(f"\nlerobot closed loop: {k}/{len(results)} held-out layouts {HELD_OUT}, episode wall {wall} s")
    # the bundled checkpoint solves 88/100 held-out layouts in the simulator's own loop; measured here: 4/5
    assert k >= 3, results
