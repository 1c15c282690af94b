"""DELTA_EE -> OSC_POSE: the mapping's arithmetic (pure numpy, any environment) and, in the libero venv, that
commanded displacements, rotations and gripper commands come out of LIBERO's controller as commanded."""

from __future__ import annotations

import numpy as np
import pytest

from atlasvla_client.envs.libero.actions import OscPoseMapping, step_fraction
from tests.libero.conftest import MOTION


class _Controller:
    """The attributes of robosuite's OperationalSpaceController that the mapping reads (LIBERO's values)."""

    use_delta = True
    output_max = np.array([0.05, 0.05, 0.05, 0.5, 0.5, 0.5])
    kp = np.full(6, 150.0)
    kd = 2 * np.sqrt(kp)


def _rot_z(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _log(R: np.ndarray) -> np.ndarray:
    """Rotation vector of a rotation matrix."""
    angle = np.arccos(np.clip((np.trace(R) - 1) / 2, -1.0, 1.0))
    if angle < 1e-12:
        return np.zeros(3)
    return angle / (2 * np.sin(angle)) * np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])


def test_mapping_reads_output_max_and_gains_from_the_controller():
    m = OscPoseMapping.from_controller(_Controller(), 0.05, np.eye(3))
    frac = step_fraction(150.0, 2 * np.sqrt(150.0), 0.05)
    np.testing.assert_allclose(m.max_translation, 0.05 * frac)
    np.testing.assert_allclose(m.max_rotation, 0.5 * frac)
    a = m.to_osc([m.max_translation[0] / 2, 0, 0, 0, 0, -m.max_rotation[2] / 4, 1])
    np.testing.assert_allclose(a, [0.5, 0, 0, 0, 0, -0.25, 1])


def test_mapping_clips_each_axis_to_the_per_step_limit():
    m = OscPoseMapping.from_controller(_Controller(), 0.05, np.eye(3))
    a = m.to_osc([1.0, -1.0, 0.001, 3.0, 0, 0, 0])
    assert a[0] == 1.0 and a[1] == -1.0 and 0 < a[2] < 1 and a[3] == 1.0
    assert a[6] == -1.0  # gripper 0 opens


def test_mapping_turns_base_frame_commands_into_the_world_frame():
    R_wb = _rot_z(np.pi / 2)  # base x is world y
    m = OscPoseMapping.from_controller(_Controller(), 0.05, R_wb)
    a = m.to_osc([0.005, 0, 0, 0.02, 0, 0, 0])
    assert abs(a[0]) < 1e-12 and a[1] > 0 and a[4] > 0 and abs(a[3]) < 1e-12


def test_from_osc_inverts_to_osc_inside_the_limits():
    m = OscPoseMapping.from_controller(_Controller(), 0.05, _rot_z(0.3))
    rng = np.random.default_rng(0)
    for _ in range(20):
        osc = np.r_[rng.uniform(-1, 1, 6), rng.choice([-1.0, 1.0])]
        np.testing.assert_allclose(m.to_osc(m.from_osc(osc)), osc, atol=1e-12)


def test_mapping_rejects_non_finite_actions():
    m = OscPoseMapping.from_controller(_Controller(), 0.05, np.eye(3))
    with pytest.raises(ValueError):
        m.to_osc([np.nan, 0, 0, 0, 0, 0, 0])
    with pytest.raises(ValueError):
        m.to_osc([0, 0, 0])


@pytest.mark.slow
def test_three_centimetres_along_x_move_the_hand_three_centimetres(replay):
    obs = replay(MOTION, "--segmentation")
    p0, p1 = obs["ee_pose"][0][:3, 3], obs["ee_pose"][15][:3, 3]  # 10 steps of +3 mm, then 5 at rest
    d = p1 - p0
    assert 0.024 < d[0] < 0.033, f"moved {d * 100} cm for +3 cm along x"
    assert abs(d[1]) < 0.003 and abs(d[2]) < 0.006, f"drifted off the commanded axis: {d * 100} cm"


@pytest.mark.slow
def test_a_rotation_about_base_z_turns_the_hand_about_base_z(replay):
    obs = replay(MOTION, "--segmentation")
    R0, R1 = obs["ee_pose"][15][:3, :3], obs["ee_pose"][30][:3, :3]  # 10 steps of +0.02 rad, then 5 at rest
    w = _log(R1 @ R0.T)  # base-frame rotation vector: R1 = Exp(w) R0
    angle = float(np.linalg.norm(w))
    assert 0.16 < angle < 0.25, f"turned {angle:.3f} rad for 0.2 rad"
    assert w[2] / angle > 0.97, f"turned about {w / angle}, not base +z"
    p0, p1 = obs["ee_pose"][15][:3, 3], obs["ee_pose"][30][:3, 3]
    assert np.linalg.norm(p1 - p0) < 0.006, "the hand turned about a point other than the end-effector"


@pytest.mark.slow
def test_gripper_command_closes_the_gripper(replay):
    obs = replay(MOTION, "--segmentation")
    g = obs["gripper"]
    assert g[0] < 0.1, f"open after settling, got {g[0]:.2f}"
    assert g[30] < 0.1 and g[-1] > 0.9, f"closing: {np.round(g[30:], 2)}"
