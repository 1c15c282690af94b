"""The calibration command on a rendered checkerboard session: images of a board made with known intrinsics and a
known camera mounting (OpenCV's own projection, ``warpPerspective`` of a board texture), the end-effector poses
that mounting implies; ``calibrate`` must give back the intrinsics (in the service's pixel-centre convention) and
T_h2e, and refuse a session whose board it cannot find, naming the field. Main venv: OpenCV, no LeRobot."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from atlasvla_client.envs.lerobot.calibrate import Board, calibrate_session, write_session
from atlasvla_client.envs.lerobot.calibration import load_calibration
from atlasvla_client.envs.lerobot.errors import BridgeInputError

W, H = 320, 240
K_OPENCV = np.array([[300.0, 0.0, 161.0], [0.0, 298.0, 118.5], [0.0, 0.0, 1.0]])  # pixel centres at integers
BOARD = Board(8, 6, 0.02)  # inner corners; 9 x 7 squares of 2 cm
PX = 24  # texture pixels per square


def _rot(axis: str, deg: float) -> np.ndarray:
    c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    R = {
        "x": [[1, 0, 0], [0, c, -s], [0, s, c]],
        "y": [[c, 0, s], [0, 1, 0], [-s, 0, c]],
        "z": [[c, -s, 0], [s, c, 0], [0, 0, 1]],
    }
    return np.array(R[axis], float)


def _pose(R: np.ndarray, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


H2E = _pose(_rot("z", 90) @ _rot("x", -12), [0.01, 0.055, 0.035])  # the camera on the hand, OpenCV axes
BOARD_IN_BASE = _pose(np.eye(3), [0.45, -0.07, 0.0])  # flat on the table, corner (0, 0) there


def _texture() -> tuple[np.ndarray, np.ndarray]:
    """The board image (white margin of one square) and the map of its pixels to board metres [3, 3]."""
    sq_x, sq_y = BOARD.cols + 1, BOARD.rows + 1
    tex = np.full(((sq_y + 2) * PX, (sq_x + 2) * PX), 255, np.uint8)
    for i in range(sq_x):
        for j in range(sq_y):
            if (i + j) % 2 == 0:
                tex[(j + 1) * PX : (j + 2) * PX, (i + 1) * PX : (i + 2) * PX] = 0
    s = BOARD.square_m / PX  # texture pixel (u, v) -> board (x, y): the first inner corner at 2 squares in
    to_board = np.array([[s, 0, -2 * BOARD.square_m], [0, s, -2 * BOARD.square_m], [0, 0, 1]])
    return tex, to_board


def _render_session(folder: Path, views: int = 12, seed: int = 0) -> list[np.ndarray]:
    """``views`` images of the board from cameras above it at different tilts; returns the true ee poses."""
    folder.mkdir(parents=True, exist_ok=True)
    tex, to_board = _texture()
    centre = BOARD_IN_BASE[:3, 3] + [BOARD.cols * BOARD.square_m / 2, BOARD.rows * BOARD.square_m / 2, 0]
    rng = np.random.default_rng(seed)
    entries, poses = [], []
    for k in range(views):
        tilt = _rot("z", rng.uniform(-40, 40)) @ _rot("x", rng.uniform(-20, 20)) @ _rot("y", rng.uniform(-20, 20))
        R_cam = tilt @ np.diag([1.0, -1.0, -1.0])  # looking down, then tilted
        dist = rng.uniform(0.22, 0.32)
        cam = _pose(R_cam, centre - R_cam[:, 2] * dist + rng.uniform(-0.01, 0.01, 3))  # the board centre ahead
        T_cam_board = np.linalg.inv(cam) @ BOARD_IN_BASE
        Hm = K_OPENCV @ T_cam_board[:3][:, [0, 1, 3]] @ to_board  # texture pixel -> image pixel
        img = cv2.warpPerspective(tex, Hm, (W, H), flags=cv2.INTER_AREA, borderValue=150)
        name = f"view_{k:03d}.png"
        assert cv2.imwrite(str(folder / name), img)
        ee = cam @ np.linalg.inv(H2E)
        entries.append({"image": name, "ee_pose": ee.tolist()})
        poses.append(ee)
    write_session(str(folder), "wrist", entries)
    return poses


def _angle_deg(R: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1))))


def test_calibrate_recovers_the_intrinsics_and_the_camera_mounting_from_a_board_session(tmp_path: Path):
    _render_session(tmp_path)
    out = tmp_path / "wrist.json"
    result = calibrate_session(str(tmp_path), BOARD, ee_frame="gripper_frame_link", out=str(out))
    assert result.views == 12 and result.skipped == [] and result.rms_px < 0.5
    cal = load_calibration(str(out))  # what the bridge will read, validated
    K = cal.intrinsics
    assert (K.width, K.height) == (W, H) and cal.camera == "wrist" and cal.ee_frame == "gripper_frame_link"
    assert K.fx == pytest.approx(300.0, rel=0.01) and K.fy == pytest.approx(298.0, rel=0.01)
    # the service's pixel centres are at +0.5: OpenCV's principal point plus one half
    assert K.cx == pytest.approx(161.5, abs=1.5) and K.cy == pytest.approx(119.0, abs=1.5)
    got = cal.hand_to_camera
    assert np.linalg.norm(got[:3, 3] - H2E[:3, 3]) < 0.003  # metres
    assert _angle_deg(got[:3, :3].T @ H2E[:3, :3]) < 0.5
    assert "12 views" in cal.note and abs(result.distortion[0]) < 0.02 and abs(result.distortion[1]) < 0.1
    assert result.warnings == []  # a pinhole camera: no distortion to warn about


def test_a_session_without_the_board_is_refused_naming_the_field(tmp_path: Path):
    _render_session(tmp_path, views=6)
    with pytest.raises(BridgeInputError, match=r"session.views: the 7x5 board was found in 0 of 6 views"):
        calibrate_session(str(tmp_path), Board(7, 5, 0.02), ee_frame="link")  # not this board's corner count
    (tmp_path / "session.json").write_text(json.dumps({"format": "something else"}))
    with pytest.raises(BridgeInputError, match="is not a calibration session"):
        calibrate_session(str(tmp_path), BOARD, ee_frame="link")
    with pytest.raises(BridgeInputError, match="board: expected COLSxROWS"):
        Board.parse("nine by six", 0.025)


def test_the_calibrate_command_writes_the_file_the_bridge_reads(tmp_path: Path):
    _render_session(tmp_path / "session")
    out = tmp_path / "cal.json"
    cmd = [sys.executable, "-m", "atlasvla_client.envs.lerobot", "calibrate", str(tmp_path / "session"), "--board",
           "8x6", "--square", "0.02", "--ee-frame", "gripper_frame_link", "--out", str(out)]  # fmt: skip
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    doc = json.loads(proc.stdout.strip().splitlines()[-1])
    assert doc["views"] == 12 and doc["out"] == str(out) and load_calibration(str(out)).camera == "wrist"
    joints_only = tmp_path / "joints"
    joints_only.mkdir()
    write_session(str(joints_only), "wrist", [{"image": "view_000.png", "joints": {"a": 1.0}}])
    (joints_only / "view_000.png").write_bytes((tmp_path / "session" / "view_000.png").read_bytes())
    proc = subprocess.run(cmd[:4] + [str(joints_only)] + cmd[5:], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 2 and "urdf: session.views[0] has joint readings: give --urdf" in proc.stderr


def test_capture_records_each_views_image_and_joint_readings_from_a_lerobot_robot(run_lerobot, tmp_path: Path):
    session = tmp_path / "session"
    proc = run_lerobot("capture-calibration", "--robot.type=atlasvla_panda", "--robot.image_size=64", "--camera",
                       "wrist", "--out", str(session), "--views", "2", "--interval", "0")  # fmt: skip
    assert json.loads(proc.stdout.strip().splitlines()[-1])["views"] == 2
    doc = json.loads((session / "session.json").read_text())
    assert doc["camera"] == "wrist" and [v["image"] for v in doc["views"]] == ["view_000.png", "view_001.png"]
    assert set(doc["views"][0]["joints"]) == {*(f"panda_joint{i}" for i in range(1, 8)), "gripper"}
    img = cv2.imread(str(session / "view_000.png"))
    assert img.shape == (64, 64, 3) and img.std() > 1  # the simulated wrist camera's frame
    proc = run_lerobot("capture-calibration", "--robot.type=atlasvla_panda", "--camera", "front", "--out",
                       str(tmp_path / "x"), expect=2)  # fmt: skip
    assert "camera: the robot has no camera 'front'; its cameras: ['wrist'" in proc.stderr
