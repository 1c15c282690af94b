"""The wrist camera's calibration file: what it holds, and every way it is refused (the field named)."""

from __future__ import annotations

import copy
import json
from pathlib import Path
from typing import Any, Dict

import numpy as np
import pytest

from atlasvla_client.camera import CameraIntrinsics
from atlasvla_client.envs.lerobot.calibration import load_calibration, parse_calibration, write_calibration
from atlasvla_client.envs.lerobot.errors import BridgeInputError

T_H2E = [[0.0, -0.98481, -0.17365, 0.06], [1.0, 0.0, 0.0, 0.0], [0.0, -0.17365, 0.98481, -0.08], [0.0, 0.0, 0.0, 1.0]]
GOOD: Dict[str, Any] = {
    "format": "atlasvla-camera-calibration",
    "version": 1,
    "camera": "wrist",
    "ee_frame": "panda_grasptarget",
    "intrinsics": {"fx": 110.85, "fy": 110.85, "cx": 64.0, "cy": 64.0, "width": 128, "height": 128},
    "hand_to_camera": T_H2E,
}


def _with(path: str, value: Any) -> Dict[str, Any]:
    """GOOD with the value at ``path`` ('a.b' or 'hand_to_camera.0.0') replaced (None deletes it)."""
    doc = copy.deepcopy(GOOD)
    *parents, last = path.split(".")
    node: Any = doc
    for p in parents:
        node = node[int(p)] if isinstance(node, list) else node[p]
    key: Any = int(last) if isinstance(node, list) else last
    if value is None:
        del node[key]
    else:
        node[key] = value
    return doc


def test_a_calibration_file_round_trips_through_write_and_load(tmp_path: Path):
    K = CameraIntrinsics(fx=200.0, fy=201.0, cx=63.5, cy=47.5, width=128, height=96)
    written = write_calibration(str(tmp_path / "sub" / "cal.json"), "wrist", "gripper_frame_link", K, T_H2E, "bench")
    cal = load_calibration(str(tmp_path / "sub" / "cal.json"))
    assert cal.camera == "wrist" and cal.ee_frame == "gripper_frame_link" and cal.note == "bench"
    assert cal.intrinsics == K == written.intrinsics
    np.testing.assert_allclose(cal.hand_to_camera, T_H2E)
    assert json.loads((tmp_path / "sub" / "cal.json").read_text())["format"] == "atlasvla-camera-calibration"


@pytest.mark.parametrize(
    "path, value, field, words",
    [
        ("format", "something-else", "calibration.format", "atlasvla-camera-calibration"),
        ("version", 2, "calibration.version", "must be 1"),
        ("camera", "", "calibration.camera", "non-empty"),
        ("ee_frame", None, "calibration.ee_frame", "non-empty"),
        ("intrinsics.fx", 0.0, "calibration.intrinsics.fx", "> 0"),
        ("intrinsics.fy", -3.0, "calibration.intrinsics.fy", "> 0"),
        ("intrinsics.cx", 400.0, "calibration.intrinsics.cx", "[0, 128]"),
        ("intrinsics.width", 0, "calibration.intrinsics.width", "positive integer"),
        ("intrinsics.height", 96.5, "calibration.intrinsics.height", "positive integer"),
        ("intrinsics.k1", 0.1, "calibration.intrinsics.k1", "unknown key"),
        ("intrinsics.cy", None, "calibration.intrinsics.cy", "missing"),
        ("distortion", [0.1, 0.0], "calibration.distortion", "unknown key"),
        ("hand_to_camera", None, "calibration.hand_to_camera", "missing"),
        ("hand_to_camera", [[1, 0, 0], [0, 1, 0], [0, 0, 1]], "calibration.hand_to_camera", "4x4"),
        ("hand_to_camera.1.2", float("nan"), "calibration.hand_to_camera[1][2]", "finite"),
        ("hand_to_camera.0.1", "x", "calibration.hand_to_camera[0][1]", "number"),
        ("hand_to_camera.3", [0.0, 0.0, 0.1, 1.0], "calibration.hand_to_camera", "last row"),
        ("hand_to_camera.2.3", 80.0, "calibration.hand_to_camera[:3, 3]", "millimetres"),
    ],
)
def test_a_bad_calibration_is_refused_naming_the_field(path: str, value: Any, field: str, words: str):
    with pytest.raises(BridgeInputError) as err:
        parse_calibration(_with(path, value))
    assert err.value.field == field
    assert words in err.value.message


def test_a_calibration_whose_rotation_is_not_rigid_is_refused():
    scaled = (np.array(T_H2E) @ np.diag([1.1, 1.1, 1.1, 1.0])).tolist()
    with pytest.raises(BridgeInputError, match="orthonormal") as err:
        parse_calibration(_with("hand_to_camera", scaled))
    assert err.value.field == "calibration.hand_to_camera"
    mirrored = (np.array(T_H2E) @ np.diag([1.0, 1.0, -1.0, 1.0])).tolist()  # an axis flipped: det -1
    with pytest.raises(BridgeInputError, match="det"):
        parse_calibration(_with("hand_to_camera", mirrored))


def test_a_calibration_file_that_does_not_parse_is_refused_naming_the_file(tmp_path: Path):
    bad = tmp_path / "cal.json"
    bad.write_text('{"format": "atlasvla-camera-calibration", "version": 1,')
    with pytest.raises(BridgeInputError, match="is not JSON") as err:
        load_calibration(str(bad))
    assert str(bad) in err.value.field
    with pytest.raises(BridgeInputError, match="cannot be read"):
        load_calibration(str(tmp_path / "absent.json"))
    bad.write_text("[1, 2]")
    with pytest.raises(BridgeInputError, match="JSON object"):
        load_calibration(str(bad))


def test_the_simulated_panda_calibration_is_the_simulators_own_camera(tmp_path: Path):
    pytest.importorskip("pybullet")
    from atlasvla_client.envs.lerobot.sim import write_sim_calibration
    from atlasvla_client.envs.pybullet.env import PandaTabletopEnv

    write_sim_calibration(str(tmp_path / "sim.json"), image_size=96, fov_deg=50.0)
    cal = load_calibration(str(tmp_path / "sim.json"))
    with PandaTabletopEnv(image_size=96, fov_deg=50.0, render_wrist=False) as env:
        assert cal.intrinsics == env.intrinsics
        np.testing.assert_allclose(cal.hand_to_camera, env.hand_to_camera, atol=1e-12)
    assert (cal.camera, cal.ee_frame) == ("wrist", "panda_grasptarget")
