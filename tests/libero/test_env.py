"""LiberoEnv's camera conventions against the simulator's ground truth: an object's position projected with the
env's intrinsics and ``ee_pose @ hand_to_camera`` lands in that object's segmentation mask, and the depth there
lifts back onto the object (LIBERO-Object task 0 in the libero venv, through ``atlasvla_client.envs.libero replay``)."""

from __future__ import annotations

import json
import subprocess
from typing import Dict, List

import numpy as np
import pytest

from tests.libero.conftest import MOTION, ROOT, libero_env

pytestmark = pytest.mark.slow(seconds=34)


def _lift(obs: Dict[str, np.ndarray], rows: np.ndarray, cols: np.ndarray, T_cam: np.ndarray) -> np.ndarray:
    """Base-frame points of pixel centres (rows, cols) at their depth."""
    fx, fy, cx, cy = obs["intrinsics"][:4]
    z = obs["depth"][rows, cols].astype(np.float64)
    pts = np.stack([(cols + 0.5 - cx) / fx * z, (rows + 0.5 - cy) / fy * z, z], axis=1)
    return pts @ T_cam[:3, :3].T + T_cam[:3, 3]


def _checked_objects(obs: Dict[str, np.ndarray]) -> List[str]:
    """Assert the camera model on every object in view; return the names whose centre is in the image."""
    fx, fy, cx, cy, width, height = obs["intrinsics"]
    T_cam = obs["ee_pose"][-1] @ obs["hand_to_camera"]  # camera pose in the base frame
    world_to_cam = np.linalg.inv(T_cam)
    checked = []
    for k, name in enumerate(obs["object_names"]):
        mask = obs["object_mask"][k]
        if mask.sum() < 40:
            continue
        lo, hi = obs["object_bounds"][k]
        # every pixel that sees the object lifts (pixel centre, depth) into the object's bounds
        rows, cols = np.nonzero(mask)
        pts = _lift(obs, rows, cols, T_cam)
        inside = np.all((pts > lo - 0.01) & (pts < hi + 0.01), axis=1).mean()
        assert inside > 0.95, f"{name}: only {inside:.1%} of its pixels lift into its bounds"
        centre = (lo + hi) / 2.0
        p = world_to_cam[:3, :3] @ centre + world_to_cam[:3, 3]
        assert p[2] > 0, f"{name} is behind the camera"
        u, v = fx * p[0] / p[2] + cx, fy * p[1] / p[2] + cy
        if not (2 <= u < width - 2 and 2 <= v < height - 2):
            continue
        r, c = int(v), int(u)
        assert mask[r - 1 : r + 2, c - 1 : c + 2].any(), f"{name}: centre projects to ({u:.1f}, {v:.1f}), off its mask"
        # the depth there is the camera-frame z of the object's surface seen along that ray
        hit = _lift(obs, np.array([r]), np.array([c]), T_cam)[0]
        gap = np.maximum(lo - hit, hit - hi).clip(0).max()
        assert gap < 0.02, f"{name}: depth at its centre pixel lifts {gap * 100:.1f} cm outside it"
        checked.append(str(name))
    return checked


def test_objects_project_into_their_masks_at_the_initial_state(replay):
    obs = replay([], "--segmentation")
    assert obs["rgb"].shape == (128, 128, 3) and obs["rgb"].dtype == np.uint8
    assert obs["depth"].shape == (128, 128) and obs["depth"].dtype == np.float32
    assert len(_checked_objects(obs)) >= 3


def test_objects_project_into_their_masks_after_the_hand_moved_and_turned(replay):
    obs = replay(MOTION, "--segmentation")
    assert not np.allclose(obs["ee_pose"][0], obs["ee_pose"][-1], atol=1e-2)
    assert len(_checked_objects(obs)) >= 3


def test_hand_to_camera_is_the_simulator_camera_pose_in_the_hand_frame(replay):
    obs = replay(MOTION, "--segmentation")
    T_cam = obs["ee_pose"][-1] @ obs["hand_to_camera"]
    np.testing.assert_allclose(T_cam, obs["camera_pose"], atol=1e-6)
    R = obs["hand_to_camera"][:3, :3]
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-9)
    assert np.linalg.det(R) > 0.999


def test_intrinsics_are_the_pinhole_of_the_camera_fovy(replay):
    obs = replay([], "--segmentation")
    fx, fy, cx, cy, width, height = obs["intrinsics"]
    assert (width, height) == (128, 128)
    assert fx == fy and (cx, cy) == (64.0, 64.0)
    # LIBERO's wrist camera has a 75 degree vertical field of view
    np.testing.assert_allclose(fy, 128 / (2 * np.tan(np.radians(75.0) / 2)), rtol=1e-9)


def test_depth_is_metres_along_the_optical_axis(replay):
    obs = replay([], "--segmentation")
    depth = obs["depth"]
    assert np.isfinite(depth).all()
    # the hand starts ~0.24 m above the floor: every pixel sees something between the fingers and the floor
    assert 0.02 < float(depth.min()) and float(depth.max()) < 1.0


#: Run in the libero venv: one env used for an episode that ends with the gripper closing, then reset to initial
#: state 3, against a freshly built env reset to it; both then take the same 60 steps (the gripper toggling).
_REUSE_SCRIPT = r"""
import json
import numpy as np
from atlasvla_client.envs.libero.env import LiberoEnv

used = LiberoEnv("libero_object", 0, image_size=64)
used.reset(0)
rng = np.random.default_rng(0)
for t in range(40):
    a = rng.uniform(-1, 1, 7)
    a[6] = 1.0
    used.step_osc(a)
sim_before = used.sim
a_obs = used.reset(3)
fresh = LiberoEnv("libero_object", 0, image_size=64)
b_obs = fresh.reset(3)
first = {k: float(np.abs(np.asarray(a_obs[k], float) - np.asarray(b_obs[k], float)).max())
         for k in ("rgb", "depth", "ee_pose", "joints", "gripper")}
steps = []
for t in range(60):
    a = rng.uniform(-1, 1, 7)
    a[6] = 1.0 if (t // 15) % 2 else -1.0
    used.step_osc(a)
    fresh.step_osc(a)
    steps.append(float(np.abs(used.get_state() - fresh.get_state()).max()))
print(json.dumps(dict(first=first, steps=steps, same_sim=used.sim is sim_before)))
"""


def test_a_reused_env_resets_to_an_initial_state_as_a_freshly_built_one(libero_python):
    """`reset(init_state)` restores the sim in place (no model reload): the observation is a fresh env's exactly,
    and the same actions keep both within 1e-5 (two freshly built envs differ by up to ~1e-6 here; a gripper
    integrator left from the last episode puts them ~5e-5 apart within 30 steps)."""
    proc = subprocess.run(
        [libero_python, "-c", _REUSE_SCRIPT],
        capture_output=True,
        text=True,
        env=libero_env(),
        stdin=subprocess.DEVNULL,
        timeout=600,
        cwd=ROOT,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    res = json.loads(proc.stdout.strip().splitlines()[-1])
    assert res["same_sim"], "reset(init_state) rebuilt the sim"
    assert all(v == 0.0 for v in res["first"].values()), res["first"]
    assert max(res["steps"]) < 1e-5, res["steps"]
