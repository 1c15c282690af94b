"""The per-step safety limits between a DELTA_EE action and the arm: Cartesian step, workspace box, joint step, and
the binary gripper mapping."""

from __future__ import annotations

import logging

import numpy as np
import pytest

from atlasvla_client.envs.lerobot.errors import BridgeInputError
from atlasvla_client.envs.lerobot.safety import (
    GripperMapping,
    SafetyEvents,
    SafetyLimits,
    limit_joint_step,
    safe_target_pose,
)
from atlasvla_client.envs.pybullet.geometry import so3_exp, so3_log

LIMITS = SafetyLimits(
    max_joint_step=5.0,
    max_translation_m=0.02,
    max_rotation_rad=0.1,
    workspace_low=(0.2, -0.3, 0.05),
    workspace_high=(0.7, 0.3, 0.5),
)


def _pose(p=(0.45, 0.0, 0.2), R=None) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0]) if R is None else R
    T[:3, 3] = p
    return T


def test_a_small_action_moves_the_target_exactly_as_the_simulator_applies_it():
    T, ev = _pose(), SafetyEvents()
    a = [0.01, -0.005, 0.002, 0.0, 0.02, -0.03, 1.0]
    out = safe_target_pose(T, a, LIMITS, ev)
    np.testing.assert_allclose(out[:3, 3], T[:3, 3] + a[:3])
    np.testing.assert_allclose(out[:3, :3], so3_exp(a[3:6]) @ T[:3, :3], atol=1e-12)  # R_next = Exp(dr) @ R
    assert ev.as_dict()["translation_clipped"] == ev.rotation == ev.workspace == 0


def test_a_translation_over_the_step_limit_is_scaled_to_it_keeping_its_direction():
    T, ev = _pose(), SafetyEvents()
    out = safe_target_pose(T, [0.03, 0.04, 0.0, 0, 0, 0, 0], LIMITS, ev)
    step = out[:3, 3] - T[:3, 3]
    assert np.linalg.norm(step) == pytest.approx(0.02)
    np.testing.assert_allclose(step / np.linalg.norm(step), [0.6, 0.8, 0.0])
    assert ev.translation == 1


def test_a_rotation_over_the_step_limit_is_scaled_to_it_about_the_same_axis():
    T, ev = _pose(), SafetyEvents()
    out = safe_target_pose(T, [0, 0, 0, 0.0, 0.0, 0.5, 0], LIMITS, ev)
    dr = so3_log(out[:3, :3] @ T[:3, :3].T)
    np.testing.assert_allclose(dr, [0.0, 0.0, 0.1], atol=1e-12)
    assert ev.rotation == 1


def test_a_target_outside_the_workspace_box_is_clipped_to_it_and_logged(caplog: pytest.LogCaptureFixture):
    T, ev = _pose(p=(0.69, 0.0, 0.06)), SafetyEvents()
    with caplog.at_level(logging.WARNING, logger="atlasvla_client.envs.lerobot.safety"):
        out = safe_target_pose(T, [0.02, 0.0, -0.02, 0, 0, 0, 0], LIMITS, ev, step=7)
    np.testing.assert_allclose(out[:3, 3], [0.7, 0.0, 0.05])
    assert ev.workspace == 1
    assert "step 7" in caplog.text and "outside the workspace box" in caplog.text


def test_an_end_effector_outside_the_box_walks_back_no_faster_than_the_step_limit():
    T, ev = _pose(p=(0.45, 0.0, 0.9)), SafetyEvents()  # 40 cm above the box
    out = safe_target_pose(T, [0, 0, 0, 0, 0, 0, 0], LIMITS, ev)
    np.testing.assert_allclose(out[:3, 3], [0.45, 0.0, 0.88])
    assert ev.workspace == 1


def test_a_joint_target_further_than_the_joint_step_limit_is_clipped_per_joint():
    ev = SafetyEvents()
    q = limit_joint_step([10.0, 0.0, -5.0], [30.0, 2.0, -20.0], 5.0, ev)
    np.testing.assert_allclose(q, [15.0, 2.0, -10.0])
    assert ev.joint_step == 1
    np.testing.assert_allclose(limit_joint_step([1.0], [3.0], 5.0, ev), [3.0])
    assert ev.joint_step == 1


def test_a_non_finite_action_is_refused_before_any_target_is_made():
    with pytest.raises(ValueError, match="7 finite"):
        safe_target_pose(_pose(), [0, 0, float("nan"), 0, 0, 0, 0], LIMITS, SafetyEvents())
    with pytest.raises(ValueError, match="7 finite"):
        safe_target_pose(_pose(), [0, 0, 0], LIMITS, SafetyEvents())


@pytest.mark.parametrize(
    "kwargs, field",
    [
        (dict(max_joint_step=0.0), "max_joint_step"),
        (dict(max_translation_m=float("inf")), "max_translation_m"),
        (dict(max_rotation_rad=-0.1), "max_rotation_rad"),
        (dict(workspace_low=(0.2, 0.3, 0.05)), "workspace"),
        (dict(workspace_high=(0.7, 0.3)), "workspace"),
        (dict(workspace_high=(0.7, float("nan"), 0.5)), "workspace"),
    ],
)
def test_limits_that_cannot_be_enforced_are_refused_naming_the_option(kwargs: dict, field: str):
    base = LIMITS.as_dict()
    base.update(kwargs)
    with pytest.raises(BridgeInputError) as err:
        SafetyLimits(**base)
    assert err.value.field == field


def test_the_gripper_maps_between_the_robots_positions_and_the_services_binary_gripper():
    g = GripperMapping("gripper.pos", open_pos=100.0, closed_pos=0.0)
    assert (g.state(100.0), g.state(0.0), g.state(25.0), g.state(130.0)) == (0.0, 1.0, 0.75, 0.0)
    assert (g.command(0.0), g.command(0.49), g.command(0.5), g.command(1.0)) == (100.0, 100.0, 0.0, 0.0)
    inverted = GripperMapping("gripper.pos", open_pos=5.0, closed_pos=45.0)  # a gripper that closes upwards
    assert (inverted.state(45.0), inverted.command(1.0)) == (1.0, 45.0)
    with pytest.raises(BridgeInputError, match="differ"):
        GripperMapping("gripper.pos", 10.0, 10.0)
