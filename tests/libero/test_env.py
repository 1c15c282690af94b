"""LiberoEnv's camera conventions against the simulator's ground truth: an object's position projected with the
env's intrinsics and ``ee_pose @ hand_to_camera`` lands in that object's segmentation mask, and the depth there
lifts back onto the object (LIBERO-Object task 0 in the libero venv, through ``atlasvla_client.libero replay``)."""

from __future__ import annotations

from typing import Dict, List

import numpy as np
import pytest

from tests.libero.conftest import MOTION

pytestmark = pytest.mark.slow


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
