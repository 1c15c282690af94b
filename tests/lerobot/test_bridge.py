"""The bridge's logic without LeRobot: which robot features it takes and refuses, the URDF joint check, what one
step sends, and the rule on a lost or slow service (the arm holds; no stale action is sent)."""

from __future__ import annotations

import time
from pathlib import Path
from types import SimpleNamespace
from typing import Any, List, Optional

import numpy as np
import pytest

from atlasvla_client.camera import CameraIntrinsics
from atlasvla_client.envs.lerobot.bridge import DeadlineClient, LeRobotArmEnv, inspect_robot, run_lerobot_episode
from atlasvla_client.envs.lerobot.calibration import CameraCalibration
from atlasvla_client.envs.lerobot.errors import BridgeInputError
from atlasvla_client.envs.lerobot.kinematics import ArmKinematics, check_urdf_joints, read_urdf
from atlasvla_client.envs.lerobot.safety import GripperMapping, SafetyLimits
from atlasvla_client.errors import PolicyError
from atlasvla_client.executor import ActionChunkExecutor
from tests.lerobot.conftest import FakeArm, FakeKinematics

LIMITS = SafetyLimits(
    max_joint_step=5.0,
    max_translation_m=0.02,
    max_rotation_rad=0.1,
    workspace_low=(0.2, -0.3, 0.05),
    workspace_high=(0.7, 0.3, 0.5),
)
GRIPPER = GripperMapping("gripper.pos", open_pos=100.0, closed_pos=0.0)
PANDA = [f"panda_joint{i}" for i in range(1, 8)]


def _calibration(width: int = 10, height: int = 8, camera: str = "wrist") -> CameraCalibration:
    K = CameraIntrinsics(fx=10.0, fy=10.0, cx=width / 2, cy=height / 2, width=width, height=height)
    return CameraCalibration(camera, "tool", K, np.eye(4))


def _env(arm: Optional[FakeArm] = None, **kw: Any) -> LeRobotArmEnv:
    arm = FakeArm() if arm is None else arm
    layout = inspect_robot(arm, _calibration(), **kw)
    return LeRobotArmEnv(arm, layout, _calibration(), FakeKinematics(), LIMITS, GRIPPER, "pick", fps=0)


# -- the robot's features -------------------------------------------------------------------------------------


def test_the_wrist_camera_depth_gripper_and_joints_are_taken_from_the_robots_features():
    layout = inspect_robot(FakeArm(), _calibration())
    assert (layout.camera, layout.depth, layout.gripper) == ("wrist", "wrist_depth", "gripper.pos")
    assert layout.joints == ["j1", "j2", "j3"] and layout.image_size == (8, 10)
    assert inspect_robot(FakeArm(), _calibration(), depth="none").depth is None
    assert inspect_robot(FakeArm(depth=False), _calibration()).depth is None  # no depth map: learned depth


def test_a_robot_without_the_named_camera_is_refused_naming_its_cameras():
    arm = FakeArm(cameras={"front": (8, 10, 3), "top": (8, 10, 3)}, depth=False)
    with pytest.raises(BridgeInputError, match=r"no camera 'wrist'; its cameras: \['front', 'top'\]") as err:
        inspect_robot(arm, _calibration())
    assert err.value.field == "camera"
    with pytest.raises(BridgeInputError, match="not the calibration file's camera 'wrist'"):
        inspect_robot(arm, _calibration(), camera="front")


def test_a_calibration_for_another_image_size_than_the_camera_gives_is_refused():
    with pytest.raises(BridgeInputError, match="12x8 does not match camera 'wrist'") as err:
        inspect_robot(FakeArm(), _calibration(width=12))
    assert err.value.field == "calibration.intrinsics"


def test_a_named_depth_map_the_robot_lacks_is_refused():
    with pytest.raises(BridgeInputError, match=r"no depth map 'front_depth'; its depth maps: \['wrist_depth'\]"):
        inspect_robot(FakeArm(), _calibration(), depth="front_depth")


def test_a_robot_without_the_gripper_joint_or_with_non_position_actions_is_refused():
    with pytest.raises(BridgeInputError, match="no gripper joint 'hand.pos'") as err:
        inspect_robot(FakeArm(), _calibration(), gripper="hand")
    assert err.value.field == "gripper"

    class VelocityArm(FakeArm):
        action_features = {"j1.vel": float, "gripper.pos": float}

    with pytest.raises(BridgeInputError, match=r"\['j1.vel'\] are not joint positions"):
        inspect_robot(VelocityArm(), _calibration())
    with pytest.raises(BridgeInputError, match="j9"):
        inspect_robot(FakeArm(), _calibration(), joints=["j1", "j9"])


# -- the URDF ---------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def panda_urdf() -> str:
    pytest.importorskip("pybullet_data")
    from atlasvla_client.envs.lerobot.sim import panda_urdf_path

    return panda_urdf_path()


def test_the_panda_urdf_chain_to_the_grasp_target_is_its_seven_arm_joints(panda_urdf: str):
    assert check_urdf_joints(read_urdf(panda_urdf), PANDA, "panda_grasptarget") == PANDA


def test_urdf_joints_that_do_not_match_the_robots_are_refused_naming_both(panda_urdf: str):
    model = read_urdf(panda_urdf)
    with pytest.raises(BridgeInputError, match=r"the chain's joints \['panda_joint7'\] are not among") as err:
        check_urdf_joints(model, PANDA[:6], "panda_grasptarget")
    assert err.value.field.endswith(".joints")
    with pytest.raises(BridgeInputError, match=r"the robot's joints \['shoulder_pan'\] are not movable joints"):
        check_urdf_joints(model, ["shoulder_pan", *PANDA], "panda_grasptarget")
    with pytest.raises(BridgeInputError, match="not movable joints"):  # a finger is on another branch
        check_urdf_joints(model, [*PANDA, "panda_finger_joint1"], "panda_grasptarget")
    with pytest.raises(BridgeInputError, match="no link 'gripper_frame_link'"):
        check_urdf_joints(model, PANDA, "gripper_frame_link")


def test_a_urdf_that_is_absent_or_not_xml_is_refused(tmp_path: Path):
    with pytest.raises(BridgeInputError, match="no such file"):
        read_urdf(str(tmp_path / "arm.urdf"))
    (tmp_path / "arm.urdf").write_text("<robot><joint name='a'")
    with pytest.raises(BridgeInputError, match="not valid XML"):
        read_urdf(str(tmp_path / "arm.urdf"))


def test_kinematics_convert_radian_joints_to_the_degrees_lerobots_solver_takes():
    calls: List[np.ndarray] = []

    class Solver:
        def forward_kinematics(self, q_deg: np.ndarray) -> np.ndarray:
            calls.append(np.array(q_deg))
            return np.eye(4)

        def inverse_kinematics(self, q_deg: np.ndarray, T: np.ndarray, **kw: float) -> np.ndarray:
            assert kw == {"position_weight": 1.0, "orientation_weight": 0.01}
            return np.asarray(q_deg) + 90.0

    kin = ArmKinematics("arm.urdf", "tool", ["a", "b"], units="rad", orientation_weight=0.01, solver=Solver())
    kin.fk([np.pi, 0.0])
    np.testing.assert_allclose(calls[-1], [180.0, 0.0])
    q, err = kin.ik([0.0, np.pi / 2], np.eye(4))
    np.testing.assert_allclose(q, [np.pi / 2, np.pi])
    assert err == 0.0
    with pytest.raises(BridgeInputError, match="joint_units"):
        ArmKinematics("arm.urdf", "tool", ["a"], units="grad", solver=Solver())


# -- one step ----------------------------------------------------------------------------------------------------


def test_an_observation_is_what_a_step_sends_depth_as_uint16_millimetres_joints_in_radians():
    env = _env()
    obs = env.observe()
    assert obs["rgb"].shape == (8, 10, 3) and obs["depth"].shape == (8, 10) and obs["depth"].dtype == np.uint16
    np.testing.assert_allclose(obs["ee_pose"][:3, 3], [0.4, 0.0, 0.3])
    np.testing.assert_allclose(obs["joints"], np.deg2rad([40.0, 0.0, 30.0]))
    assert obs["gripper"] == 0.0 and obs["success"] is False


def test_a_camera_frame_of_the_wrong_size_is_refused():
    arm = FakeArm()
    env = _env(arm)
    arm.cameras = {"wrist": (8, 12, 3)}
    with pytest.raises(BridgeInputError, match=r"expected uint8 \(8, 10, 3\)"):
        env.observe()


def test_a_step_sends_the_joint_targets_of_the_clipped_cartesian_target_and_the_gripper_position():
    arm = FakeArm()
    env = _env(arm)
    env.observe()
    env.step([0.01, 0.0, 0.005, 0, 0, 0, 1.0])  # 1 cm x, 0.5 cm z, close
    assert arm.sent[-1] == {"j1.pos": 41.0, "j2.pos": 0.0, "j3.pos": 30.5, "gripper.pos": 0.0}
    env.step([0.05, 0.0, 0.0, 0, 0, 0, 0.0])  # 5 cm: clipped to the 2 cm step limit, open
    assert arm.sent[-1]["j1.pos"] == pytest.approx(43.0) and arm.sent[-1]["gripper.pos"] == 100.0
    assert env.events.translation == 1 and env.steps == 2


def test_actions_are_sent_no_faster_than_the_control_rate():
    now = [0.0]
    naps: List[float] = []

    def sleep(s: float) -> None:
        naps.append(s)
        now[0] += s

    arm = FakeArm()
    layout = inspect_robot(arm, _calibration())
    env = LeRobotArmEnv(
        arm,
        layout,
        _calibration(),
        FakeKinematics(),
        LIMITS,
        GRIPPER,
        "pick",
        fps=10.0,
        clock=lambda: now[0],
        sleep=sleep,
    )
    env.observe()
    env.step(np.zeros(7))
    now[0] += 0.03  # the step's work took 30 ms
    env.step(np.zeros(7))
    now[0] += 0.2  # a slow step: no catching up
    env.step(np.zeros(7))
    assert naps == [pytest.approx(0.07)] and len(arm.sent) == 3


# -- a lost or slow service --------------------------------------------------------------------------------------

CHUNK_ACTION = [0.01, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]  # 1 cm along x a step, gripper closed


class FakeService:
    """An EpisodeClient whose session answers every step with a 16-action chunk of ``CHUNK_ACTION``; at step
    ``fail_at`` the call raises UNAVAILABLE, at ``slow_at`` it answers after ``delay`` seconds."""

    def __init__(self, fail_at: int = -1, slow_at: int = -1, delay: float = 0.0, fail_start: bool = False):
        self.fail_at, self.slow_at, self.delay, self.fail_start = fail_at, slow_at, delay, fail_start
        self.calls: List[tuple] = []
        self.ended: List[Optional[bool]] = []

    def start_episode(self, instruction: str, intrinsics: Any, hand_to_camera: Any, robot_id: str = "", seed: int = 0):
        if self.fail_start:
            raise PolicyError("UNAVAILABLE", "connection refused", "StartEpisode")
        return SimpleNamespace(episode_id="ep-1")

    def stream(self, episode_id: str) -> "FakeService":
        return self

    def _answer(self, kind: str, inp: Any, n: int) -> SimpleNamespace:
        t = inp.step_index
        self.calls.append((kind, t))
        if t == self.fail_at:
            raise PolicyError("UNAVAILABLE", "server went away", "StreamSteps")
        if t == self.slow_at:
            time.sleep(self.delay)
        steps = np.arange(t, t + n)
        return SimpleNamespace(actions=np.tile(CHUNK_ACTION, (n, 1)), action_steps=steps, timing={"total_ms": 1.0})

    def step(self, inp: Any) -> SimpleNamespace:
        return self._answer("step", inp, 16)

    def observe(self, inp: Any) -> SimpleNamespace:
        return self._answer("observe", inp, 0)

    def close(self) -> None:
        pass

    def end_episode(self, episode_id: str, success: Optional[bool] = None) -> None:
        self.ended.append(success)


class GrippingArm(FakeArm):
    """A closed gripper stops at 30 (an object between the fingers): measured 30, commanded 0."""

    def send_action(self, action: dict) -> dict:
        out = super().send_action(action)
        self.grip = max(30.0, float(action["gripper.pos"]))
        return out


def _episode(service: FakeService, arm: FakeArm, deadline_s: float = 1.0, max_steps: int = 12):
    env = _env(arm)
    executor = ActionChunkExecutor(mode="open_loop", open_loop_steps=4, chunk_length=16)
    result = run_lerobot_episode(service, env, executor, max_steps=max_steps, deadline_s=deadline_s)
    return env, executor, result


def _executor_actions(n: int) -> List[Any]:
    """The action dicts of the first ``n`` chunk actions (+1 cm along x each, gripper closed), float-tolerant."""
    return [pytest.approx({"j1.pos": 41.0 + i, "j2.pos": 0.0, "j3.pos": 30.0, "gripper.pos": 0.0}) for i in range(n)]


def test_a_failing_service_call_holds_the_arm_and_sends_no_action_of_the_chunk_it_still_has():
    arm = GrippingArm()
    service = FakeService(fail_at=5)  # step 5 is an observe: the chunk of step 4 still covers it
    env, executor, result = _episode(service, arm)
    assert service.calls[4:] == [("step", 4), ("observe", 5)]
    assert executor.action_for(5) is not None  # the executor had an action for step 5 ...
    hold = pytest.approx({"j1.pos": 45.0, "j2.pos": 0.0, "j3.pos": 30.0, "gripper.pos": 0.0})
    assert arm.sent == _executor_actions(5) + [hold]  # ... but after the failure only the hold went out
    assert arm.sent[-1]["gripper.pos"] == 0.0 and arm.grip == 30.0  # the gripper keeps its command, not its reading
    assert result.server_lost is not None and "step 5" in result.server_lost and "UNAVAILABLE" in result.server_lost
    assert result.steps == 5 and result.safety["holds"] == 1 and result.success is False
    assert service.ended == [False]  # EndEpisode still attempted


def test_a_service_answer_later_than_the_step_deadline_holds_the_arm_and_is_not_used():
    arm = GrippingArm()
    service = FakeService(slow_at=4, delay=0.3)  # the chunk of step 4 arrives, too late
    env, executor, result = _episode(service, arm, deadline_s=0.1)
    assert service.calls[-1] == ("step", 4)
    assert len(arm.sent) == 5 and arm.sent[:4] == _executor_actions(4)
    assert arm.sent[4] == pytest.approx({"j1.pos": 44.0, "j2.pos": 0.0, "j3.pos": 30.0, "gripper.pos": 0.0})  # hold
    assert result.server_lost is not None and "over the 0.1 s step deadline" in result.server_lost


def test_a_robot_with_its_own_hold_is_held_with_it():
    class HoldingArm(GrippingArm):
        supports_command_hold = True
        holds = 0

        def hold(self) -> None:
            self.holds += 1

    arm = HoldingArm()
    env, executor, result = _episode(FakeService(fail_at=2), arm)
    assert arm.holds == 1 and arm.sent == _executor_actions(2) and result.safety["holds"] == 1


def test_a_service_that_cannot_start_the_episode_leaves_the_arm_untouched():
    arm = FakeArm()
    with pytest.raises(PolicyError, match="connection refused"):
        _episode(FakeService(fail_start=True), arm)
    assert arm.sent == []


def test_an_episode_with_a_healthy_service_sends_one_action_per_step():
    arm = FakeArm()
    service = FakeService()
    env, executor, result = _episode(service, arm, max_steps=8)
    assert result.server_lost is None and result.steps == 8 and len(arm.sent) == 8
    assert [c[0] for c in service.calls] == ["step", "observe", "observe", "observe"] * 2
    assert result.inference_steps == [0, 4] and len(result.latencies) == 8


def test_a_step_deadline_that_is_not_a_positive_duration_is_refused():
    with pytest.raises(BridgeInputError, match="step_deadline"):
        DeadlineClient(FakeService(), 0.0, lambda: None)
