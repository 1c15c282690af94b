"""PandaTabletopEnv: camera model, action convention, render time limit, several envs at once."""

from __future__ import annotations

import math

import numpy as np
import pytest

from atlasvla_client.envs.pybullet.env import (
    DOWN,
    HAND_LINK,
    PandaTabletopEnv,
    RenderTimeoutError,
    default_hand_to_camera,
)
from atlasvla_client.envs.pybullet.geometry import invert_pose, quat_to_matrix, rot_z, so3_exp, so3_log
from atlasvla_client.envs.pybullet.tasks import COLORS


def _is_rigid(T):
    return (
        T.shape == (4, 4)
        and np.allclose(T[3], [0, 0, 0, 1])
        and np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3))
        and np.isclose(np.linalg.det(T[:3, :3]), 1.0)
    )


@pytest.mark.parametrize("size", [224, 128])
def test_intrinsics_and_hand_to_camera(make_env, size):
    env = make_env(image_size=size)
    K = env.intrinsics
    fy = (size / 2) / math.tan(math.radians(60) / 2)
    assert (K.width, K.height) == (size, size)
    assert K.fx == pytest.approx(fy) and K.fy == pytest.approx(fy)
    assert (K.cx, K.cy) == (size / 2, size / 2)
    assert set(K.as_dict()) == {"fx", "fy", "cx", "cy", "width", "height"}
    T = env.hand_to_camera
    assert _is_rigid(T)
    np.testing.assert_allclose(T, default_hand_to_camera())
    # camera sits 6 cm off the approach axis, 2.5 cm in front of the flange (0.105 behind the EE)
    np.testing.assert_allclose(T[:3, 3], [0.06, 0.0, 0.025 - 0.105])
    # optical axis ~ along the approach (EE z) axis, pitched 10 degrees towards the fingers
    assert np.degrees(np.arccos(T[2, 2])) == pytest.approx(10.0)


def test_reset_obs_format(make_env):
    env = make_env(image_size=128)
    obs = env.reset(0)
    assert obs["rgb"].dtype == np.uint8 and obs["rgb"].shape == (128, 128, 3)
    assert obs["depth"].dtype == np.float32 and obs["depth"].shape == (128, 128)
    assert np.all(obs["depth"] > 0.05) and np.all(obs["depth"] < 3.0)
    assert _is_rigid(obs["ee_pose"])
    assert obs["joints"].shape == (7,)
    assert 0.0 <= obs["gripper"] <= 0.05  # starts open
    assert obs["step"] == 0 and obs["success"] is False
    assert obs["instruction"].startswith("put the ") and obs["instruction"].endswith(" cube in the tray")
    assert {"cube", "tray"} <= set(obs["state"]["objects"])
    # the reported EE frame is panda_grasptarget: 0.105 m along hand z from panda_hand
    hand = env.bullet.getLinkState(env.robot, HAND_LINK, computeForwardKinematics=True)
    T_hand = np.eye(4)
    T_hand[:3, :3], T_hand[:3, 3] = quat_to_matrix(hand[5]), hand[4]
    np.testing.assert_allclose(
        invert_pose(T_hand) @ obs["ee_pose"], [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0.105], [0, 0, 0, 1]], atol=1e-5
    )
    assert env.third_person_rgb().shape == (240, 320, 3)


def _cube_pixels(rgb, color):
    c = (np.asarray(color[:3]) * 255).astype(int)
    diff = np.abs(rgb.astype(int) - c).max(axis=2)
    # shading darkens faces: accept anything whose hue matches closely in a relative sense
    norm = rgb.astype(float) / np.maximum(rgb.max(axis=2, keepdims=True), 1)
    ref = c / c.max()
    return (np.abs(norm - ref).max(axis=2) < 0.12) & (rgb.max(axis=2) > 60) | (diff < 30)


@pytest.mark.parametrize("size,yaw", [(224, 0.0), (128, 0.6)])
def test_camera_projection_lands_on_the_cube(make_env, size, yaw):
    """Project the cube (known 3D) with intrinsics and T_ex = ee_pose @ T_h2e: it lands on the rendered
    cube, the rendered depth equals the camera-frame z, and lifting the cube's pixels back to 3D with
    depth + intrinsics + T_ex gives points on the cube."""
    env = make_env(image_size=size)
    env.reset(3)
    cube = env.object_position("cube")
    color = COLORS[env.task.info["cube_color"]]
    # look at the cube from 25 cm above it, off-centre and rotated
    env.teleport_ee(cube + np.array([0.03, -0.02, 0.25]), rot_z(yaw) @ DOWN)
    rgb, depth = env.render_wrist()
    T_ex = env.ee_pose() @ env.hand_to_camera
    np.testing.assert_allclose(T_ex, env.camera_pose())
    K = env.intrinsics
    top = cube + np.array([0, 0, 0.025])  # centre of the top face
    p_cam = (invert_pose(T_ex) @ np.append(top, 1.0))[:3]
    assert p_cam[2] > 0
    u, v = K.project(p_cam[None])[0]
    assert 0 <= u < K.width and 0 <= v < K.height
    mask = _cube_pixels(rgb, color)
    assert mask.sum() > 20
    ui, vi = int(u), int(v)
    assert mask[vi, ui], "projected top-face centre is not on the rendered cube"
    # centroid of the cube's pixels vs projection of its centre (perspective: within a couple of px)
    p_c = (invert_pose(T_ex) @ np.append(cube, 1.0))[:3]
    uc, vc = K.project(p_c[None])[0]
    ys, xs = np.nonzero(mask)
    assert abs(xs.mean() + 0.5 - uc) < 0.03 * size and abs(ys.mean() + 0.5 - vc) < 0.03 * size
    # depth along the optical axis at the top-face centre
    assert depth[vi, ui] == pytest.approx(p_cam[2], abs=0.004)
    # lift the cube's pixels to 3D in the base frame: all within the cube's box (+ tolerance)
    d = depth[ys, xs]
    pts_cam = np.stack([(xs + 0.5 - K.cx) / K.fx * d, (ys + 0.5 - K.cy) / K.fy * d, d, np.ones_like(d)], 1)
    pts = (T_ex @ pts_cam.T).T[:, :3]
    R_cube = env.object_pose("cube")[:3, :3]
    local = (pts - cube) @ R_cube
    assert np.percentile(np.abs(local), 95, axis=0).max() < 0.025 + 0.006


def test_step_follows_delta_ee_convention(make_env):
    env = make_env(image_size=128, render_wrist=False)
    obs = env.reset(1)
    T0 = obs["ee_pose"]
    obs = env.step([0.03, -0.02, -0.04, 0, 0, 0, 0])
    np.testing.assert_allclose(obs["ee_pose"][:3, 3] - T0[:3, 3], [0.03, -0.02, -0.04], atol=0.006)
    # rotation vector in the BASE frame applied on the left: R_next = Exp(dr) @ R
    R0 = obs["ee_pose"][:3, :3]
    dr = np.array([0.0, 0.0, 0.2])
    obs = env.step([0, 0, 0, *dr, 0])
    err = so3_log(obs["ee_pose"][:3, :3] @ (so3_exp(dr) @ R0).T)
    assert np.linalg.norm(err) < 0.03
    dr = np.array([0.1, 0.0, 0.0])
    R0 = obs["ee_pose"][:3, :3]
    obs = env.step([0, 0, 0, *dr, 0])
    assert np.linalg.norm(so3_log(obs["ee_pose"][:3, :3] @ (so3_exp(dr) @ R0).T)) < 0.03
    # per-step deltas are clipped
    p0 = obs["ee_pose"][:3, 3]
    obs = env.step([1.0, 0, 0, 0, 0, 0, 0])
    assert obs["ee_pose"][0, 3] - p0[0] < env.max_translation_step + 0.005
    # gripper: 1 closes, 0 opens; state 0 open .. 1 closed
    for _ in range(3):
        obs = env.step([0, 0, 0, 0, 0, 0, 1])
    assert obs["gripper"] > 0.95
    for _ in range(3):
        obs = env.step([0, 0, 0, 0, 0, 0, 0])
    assert obs["gripper"] < 0.05
    with pytest.raises(ValueError):
        env.step([0.0] * 6)
    with pytest.raises(ValueError):
        env.step([float("nan")] * 7)


def test_several_envs_coexist_and_are_deterministic(make_env):
    a = make_env(image_size=128)
    b = make_env(image_size=128)
    assert a.client_id != b.client_id
    oa, ob = a.reset(5), b.reset(5)
    np.testing.assert_array_equal(oa["rgb"], ob["rgb"])
    b.step([0.05, 0, 0, 0, 0, 0, 0])  # moving b leaves a alone
    np.testing.assert_allclose(a.ee_pose(), oa["ee_pose"], atol=1e-4)
    for _ in range(2):
        oa = a.step([0.02, 0.01, -0.02, 0, 0, 0.05, 0])
    for _ in range(1):
        ob = b.step([-0.03, 0.01, -0.02, 0, 0, 0.05, 0])
    ob = b.step([0.02, 0.01, -0.02, 0, 0, 0.05, 0])
    c = make_env(image_size=128)
    oc = c.reset(5)
    for _ in range(2):
        oc = c.step([0.02, 0.01, -0.02, 0, 0, 0.05, 0])
    np.testing.assert_allclose(oc["ee_pose"], oa["ee_pose"], atol=1e-6)
    np.testing.assert_array_equal(oc["rgb"], oa["rgb"])
    assert c.reset(6)["instruction"] is not None  # reset again on the same client works


def test_render_time_limit(make_env):
    env = make_env(image_size=128, render_time_limit_s=1e-9)
    with pytest.raises(RenderTimeoutError, match="over the 0.000s limit"):
        env.reset(0)
    warn = make_env(image_size=128, render_time_limit_s=1e-9, on_slow_render="warn")
    obs = warn.reset(0)
    assert obs["rgb"].shape == (128, 128, 3)
    assert warn.slow_frames == 1 and len(warn.render_times) == 1
    ok = make_env(image_size=128)  # default 2 s limit: frames are far below it
    ok.reset(0)
    for _ in range(5):
        ok.step([0.0, 0.0, -0.03, 0, 0, 0, 0])
    assert ok.slow_frames == 0 and max(ok.render_times) < ok.render_time_limit_s
    with pytest.raises(ValueError):
        PandaTabletopEnv("pick-place", on_slow_render="ignore")


def test_unknown_task(make_env):
    env = make_env(task=None, image_size=128)
    with pytest.raises(ValueError, match="no task"):
        env.reset(0)
    with pytest.raises(ValueError, match="unknown task"):
        env.reset(0, task="juggle")
