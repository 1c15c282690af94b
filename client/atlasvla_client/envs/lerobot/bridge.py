"""A LeRobot ``Robot`` as the policy service sees a robot, driven by the shared closed loop.

:class:`LeRobotArmEnv` is the env adapter :func:`atlasvla_client.envs.closed_loop.drive_episode` runs (the same loop as
the pybullet and LIBERO bridges): per control step, ``observe()`` reads ``robot.get_observation()`` and turns it into
what a step sends (wrist RGB, depth, the end-effector pose by forward kinematics, the gripper state, the joints in
radians), and ``step(action)`` turns the executor's DELTA_EE action into the robot's joint-space action dict:

    DELTA_EE action (dx dy dz m, drx dry drz rad, base frame; gripper 0 open / 1 closed)
      -> Cartesian step limit -> workspace box                  (safety.safe_target_pose)
      -> inverse kinematics from the measured joints            (kinematics.ArmKinematics, LeRobot's placo solver)
      -> joint step limit                                       (safety.limit_joint_step)
      -> {"<joint>.pos": target, ..., "<gripper>.pos": open or closed}  -> robot.send_action

**A lost or slow service holds the arm.** Every step's service call (``step`` or ``observe``) goes through
:class:`DeadlineClient`. The rule: the action for control step ``t`` is sent only after the call of step ``t``
returned within ``deadline_s``. When that call raises (any failure, after the client's own retries of
``UNAVAILABLE``, if any) or returns later than ``deadline_s``, no action of any chunk is sent at step ``t`` or after
(not even one the executor still holds for ``t``): :meth:`LeRobotArmEnv.hold` runs once and the episode ends with
:class:`~atlasvla_client.envs.lerobot.errors.ServerLostError` (``EndEpisode`` is still attempted). The hold is LeRobot
0.7.1's own contract: the robot's ``hold()`` when it declares ``supports_command_hold``; otherwise a position hold,
the arm joints' targets set to the positions measured at that moment (a fresh ``get_observation()``) and the
gripper kept at its last command (so a held object is not dropped; the measured position before any command).

Bad inputs (no such camera, image size not the calibration's, no gripper joint, joints the URDF lacks) are found
by :func:`inspect_robot` from the robot's features before it is connected, so nothing is sent.

**Recording.** With a ``recorder`` (:class:`~atlasvla_client.envs.lerobot.dataset.LeRobotRecorder`), every action
sent (holds excluded) is recorded with the observation it was computed from: the frames, the state, the joint-space
action the robot applied (``action.joints``) and, as ``action``, the DELTA_EE motion the arm was commanded after the
safety limits and inverse kinematics (from the measured pose to the forward kinematics of the applied joint targets),
which is what a policy trained on the recording should learn. :func:`run_lerobot_episode` saves the episode with its
outcome, a lost service's included (as a failure).
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Callable, Dict, List, NoReturn, Optional, Sequence, Tuple

import numpy as np

from atlasvla_client.camera import CameraIntrinsics
from atlasvla_client.envs.closed_loop import drive_episode
from atlasvla_client.latency import latency_summary
from atlasvla_client.protocol import EpisodeClient, EpisodeHandle, EpisodeSession, StepReply
from atlasvla_client.requests import StepInput

from .calibration import CameraCalibration
from .errors import BridgeInputError, ServerLostError
from .kinematics import ArmKinematics
from .safety import GripperMapping, SafetyEvents, SafetyLimits, limit_joint_step, safe_target_pose

if TYPE_CHECKING:
    from atlasvla_client.executor import ActionChunkExecutor

    from .dataset import LeRobotRecorder

__all__ = [
    "DeadlineClient",
    "LeRobotArmEnv",
    "LeRobotEpisodeResult",
    "RobotLayout",
    "inspect_robot",
    "run_lerobot_episode",
]

log = logging.getLogger(__name__)

#: ``--depth`` values besides a feature key.
DEPTH_AUTO, DEPTH_NONE = "auto", "none"


@dataclass(frozen=True)
class RobotLayout:
    """Which of the robot's features the bridge uses: the wrist ``camera`` key, the ``depth`` key (None: no
    depth, the service's learned depth), the arm ``joints`` (feature names without ``.pos``, robot order) and the
    ``gripper`` feature (``<name>.pos``)."""

    camera: str
    depth: Optional[str]
    joints: List[str]
    gripper: str
    image_size: Tuple[int, int]  # (height, width), pixels


def _images(features: Dict[str, Any], channels: int) -> List[str]:
    return [k for k, v in features.items() if isinstance(v, tuple) and len(v) == 3 and v[2] == channels]


def inspect_robot(
    robot: Any,
    calibration: CameraCalibration,
    *,
    camera: Optional[str] = None,
    depth: str = DEPTH_AUTO,
    gripper: str = "gripper",
    joints: Optional[Sequence[str]] = None,
) -> RobotLayout:
    """Check the robot's features (``observation_features``, ``action_features``; no connection needed) against
    the calibration and options; return the :class:`RobotLayout`. Raises :class:`BridgeInputError` naming the
    field and what the robot has instead.

    camera: the wrist camera key (default: the calibration's ``camera``). depth: ``auto`` (the camera's
    ``<camera>_depth`` map when the robot gives one), ``none``, or a feature key. gripper: the gripper joint's name.
    joints: the arm joints (default: every ``.pos`` action feature but the gripper's)."""
    obs = dict(robot.observation_features)
    act = dict(robot.action_features)
    cam = camera or calibration.camera
    if cam != calibration.camera:
        raise BridgeInputError("camera", f"{cam!r} is not the calibration file's camera {calibration.camera!r}")
    cameras = _images(obs, 3)
    if cam not in cameras:
        raise BridgeInputError("camera", f"the robot has no camera {cam!r}; its cameras: {cameras or 'none'}")
    h, w = int(obs[cam][0]), int(obs[cam][1])
    K = calibration.intrinsics
    if (K.width, K.height) != (w, h):
        raise BridgeInputError(
            "calibration.intrinsics",
            f"width x height {K.width}x{K.height} does not match camera {cam!r}'s images, {w}x{h}",
        )
    depth_key: Optional[str]
    if depth == DEPTH_NONE:
        depth_key = None
    elif depth == DEPTH_AUTO:
        depth_key = f"{cam}_depth" if f"{cam}_depth" in _images(obs, 1) else None
    else:
        maps = _images(obs, 1)
        if depth not in maps:
            raise BridgeInputError("depth", f"the robot has no depth map {depth!r}; its depth maps: {maps or 'none'}")
        depth_key = depth
    if depth_key is not None and tuple(obs[depth_key][:2]) != (h, w):
        raise BridgeInputError(
            "depth", f"depth map {depth_key!r} is {obs[depth_key][1]}x{obs[depth_key][0]}, the camera's images {w}x{h}"
        )
    not_pos = [k for k in act if not k.endswith(".pos")]
    if not_pos:
        raise BridgeInputError("robot", f"action features {not_pos} are not joint positions; the bridge sends .pos")
    grip = f"{gripper}.pos"
    positions = [k for k in act if k.endswith(".pos")]
    if grip not in act or grip not in obs:
        raise BridgeInputError("gripper", f"the robot has no gripper joint {grip!r}; its joints: {positions}")
    arm = [k[: -len(".pos")] for k in positions if k != grip] if joints is None else list(joints)
    unknown = [j for j in arm if f"{j}.pos" not in act or f"{j}.pos" not in obs]
    if unknown or not arm:
        raise BridgeInputError("joints", f"{unknown or arm} are not joints the robot reports and takes: {positions}")
    return RobotLayout(camera=cam, depth=depth_key, joints=arm, gripper=grip, image_size=(h, w))


class LeRobotArmEnv:
    """The env adapter of :func:`~atlasvla_client.envs.closed_loop.drive_episode` over a connected LeRobot ``robot``.

    ``fps``: control rate; ``step`` waits so that two actions are at least ``1 / fps`` s apart (0: no waiting,
    for simulated robots that step their physics on each action). A robot with ``task_success()`` /
    ``task_failed()`` (a simulated one) reports the task's outcome; a real arm's episode runs to ``max_steps``."""

    def __init__(
        self,
        robot: Any,
        layout: RobotLayout,
        calibration: CameraCalibration,
        kinematics: ArmKinematics,
        limits: SafetyLimits,
        gripper: GripperMapping,
        instruction: str,
        *,
        fps: float = 10.0,
        clock: Callable[[], float] = time.monotonic,
        sleep: Callable[[float], None] = time.sleep,
        recorder: Optional["LeRobotRecorder"] = None,
    ) -> None:
        if gripper.key != layout.gripper:
            raise BridgeInputError("gripper", f"mapping for {gripper.key!r}, the layout's gripper is {layout.gripper}")
        if not (np.isfinite(fps) and fps >= 0):
            raise BridgeInputError("fps", f"must be finite and >= 0, got {fps}")
        self.robot = robot
        self.layout = layout
        self.calibration = calibration
        self.kinematics = kinematics
        self.limits = limits
        self.gripper = gripper
        self._instruction = instruction
        self.period_s = 0.0 if fps == 0 else 1.0 / float(fps)
        self._clock, self._sleep = clock, sleep
        self._next_send: Optional[float] = None
        self.events = SafetyEvents()
        self.steps = 0
        self.sent: List[Dict[str, float]] = []  # every action the robot applied, holds included, in order
        self._obs: Optional[Dict[str, Any]] = None
        self._gripper_cmd: Optional[float] = None
        self.recorder = recorder
        # a simulated robot's layout seed (its config's), recorded with the episode; 0 for a real arm
        self.layout_seed = int(getattr(getattr(robot, "config", None), "seed", 0) or 0)

    # -- what StartEpisode takes -------------------------------------------------------------------

    @property
    def instruction(self) -> str:
        return self._instruction

    @property
    def intrinsics(self) -> CameraIntrinsics:
        return self.calibration.intrinsics

    @property
    def hand_to_camera(self) -> np.ndarray:
        """T_h2e: the camera's pose (OpenCV axes) in the end-effector frame, metres."""
        return self.calibration.hand_to_camera.copy()

    # -- observation ------------------------------------------------------------------------------

    def _joint_positions(self, raw: Dict[str, Any]) -> np.ndarray:
        q = np.array([float(raw[f"{j}.pos"]) for j in self.layout.joints], dtype=np.float64)
        if not np.isfinite(q).all():
            raise BridgeInputError("joints", f"the robot reported non-finite joint positions {q.tolist()}")
        return q

    def _rgb(self, raw: Dict[str, Any]) -> np.ndarray:
        rgb = np.asarray(raw[self.layout.camera])
        h, w = self.layout.image_size
        if rgb.shape != (h, w, 3) or rgb.dtype != np.uint8:
            raise BridgeInputError(
                "camera", f"{self.layout.camera!r} gave {rgb.dtype} {rgb.shape}, expected uint8 {(h, w, 3)}"
            )
        return rgb

    def _depth(self, raw: Dict[str, Any]) -> Optional[np.ndarray]:
        """The depth map as the service takes it: uint16 millimetres kept, float metres as float32, [H, W]."""
        if self.layout.depth is None:
            return None
        d = np.asarray(raw[self.layout.depth])
        if d.ndim == 3 and d.shape[2] == 1:
            d = d[..., 0]
        if d.shape != self.layout.image_size:
            raise BridgeInputError("depth", f"{self.layout.depth!r} gave {d.shape}, expected {self.layout.image_size}")
        if d.dtype == np.uint16:
            return d
        if d.dtype.kind == "f":
            return d.astype(np.float32)
        raise BridgeInputError("depth", f"{self.layout.depth!r} is {d.dtype}: expected uint16 mm or float metres")

    def observe(self) -> Dict[str, Any]:
        """Read the robot: ``rgb``, ``depth``, ``ee_pose`` (4x4, base frame, m), ``gripper`` ([0, 1]), ``joints``
        (rad), ``success``, ``failed``, and ``q`` (the arm joints in robot units) and ``gripper_pos``."""
        raw = self.robot.get_observation()
        q = self._joint_positions(raw)
        obs: Dict[str, Any] = {
            "rgb": self._rgb(raw),
            "depth": self._depth(raw),
            "ee_pose": self.kinematics.fk(q),
            "gripper": self.gripper.state(float(raw[self.gripper.key])),
            "joints": self.kinematics.to_radians(q),
            "q": q,
            "gripper_pos": float(raw[self.gripper.key]),
            "success": bool(self.robot.task_success()) if hasattr(self.robot, "task_success") else False,
            "failed": bool(self.robot.task_failed()) if hasattr(self.robot, "task_failed") else False,
        }
        self._obs = obs
        return obs

    # -- action -----------------------------------------------------------------------------------

    def _send(self, action: Dict[str, float]) -> Dict[str, float]:
        if self.period_s > 0:
            now = self._clock()
            if self._next_send is not None and now < self._next_send:
                self._sleep(self._next_send - now)
                now = self._next_send
            self._next_send = now + self.period_s
        applied = self.robot.send_action(action)  # LeRobot robots return what they applied (e.g. clipped)
        sent = {k: float(v) for k, v in (applied if isinstance(applied, dict) else action).items()}
        self.sent.append(sent)
        return sent

    def _record(self, obs: Dict[str, Any], applied: Dict[str, float]) -> None:
        """One recorded frame: ``obs`` and the DELTA_EE motion ``applied`` commands from it (module docstring)."""
        assert self.recorder is not None
        from .dataset import delta_ee

        q = np.array([applied[f"{j}.pos"] for j in self.layout.joints], dtype=np.float64)
        closes = 1.0 if self.gripper.state(applied[self.gripper.key]) >= 0.5 else 0.0
        self.recorder.add(
            rgb=obs["rgb"],
            depth=obs["depth"],
            ee_pose=obs["ee_pose"],
            joints=obs["joints"],
            gripper=obs["gripper"],
            action=delta_ee(obs["ee_pose"], self.kinematics.fk(q), closes),
            intrinsics=self.intrinsics,
            hand_to_camera=self.hand_to_camera,
            instruction=self.instruction,
            seed=self.layout_seed,
            robot_action=np.array([applied[k] for k in self.robot.action_features], dtype=np.float32),
        )

    def joint_action(self, action: Any) -> Dict[str, float]:
        """The robot's action dict for a DELTA_EE ``action`` from the latest observation (safety applied)."""
        if self._obs is None:
            raise RuntimeError("observe() before the first action")
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        target = safe_target_pose(self._obs["ee_pose"], a, self.limits, self.events, self.steps)
        q_now = self._obs["q"]
        q_ik, err = self.kinematics.ik(q_now, target)
        self.events.max_ik_error_m = max(self.events.max_ik_error_m, err)
        q = limit_joint_step(q_now, q_ik, self.limits.max_joint_step, self.events, self.steps)
        out = {f"{j}.pos": float(v) for j, v in zip(self.layout.joints, q)}
        out[self.gripper.key] = self.gripper.command(float(a[6]))
        return out

    def step(self, action: Any) -> Dict[str, Any]:
        """Send the joint-space action of one DELTA_EE ``action``, then observe."""
        act = self.joint_action(action)
        obs = self._obs
        applied = self._send(act)
        if self.recorder is not None and obs is not None:
            self._record(obs, applied)
        self._gripper_cmd = act[self.gripper.key]
        self.steps += 1
        return self.observe()

    def hold(self) -> Optional[Dict[str, float]]:
        """Hold the arm where it is (module docstring): the robot's own ``hold()`` if it supports one (returns
        None), else a position hold at the measured joint positions, the gripper at its last command (returned)."""
        self.events.holds += 1
        if getattr(self.robot, "supports_command_hold", False):
            self.robot.hold()
            log.warning("held the arm with the robot's own hold()")
            return None
        raw = self.robot.get_observation()
        q = self._joint_positions(raw)
        act = {f"{j}.pos": float(v) for j, v in zip(self.layout.joints, q)}
        act[self.gripper.key] = float(raw[self.gripper.key]) if self._gripper_cmd is None else self._gripper_cmd
        self.robot.send_action(act)
        self.sent.append(act)
        log.warning("held the arm at its measured joint positions %s", np.round(q, 3).tolist())
        return act


class _DeadlineSession:
    """A step session whose every call must succeed within ``deadline_s``; otherwise ``on_lost()`` then
    :class:`ServerLostError`."""

    def __init__(self, session: EpisodeSession, deadline_s: float, on_lost: Callable[[], Any]) -> None:
        self._session, self._deadline_s, self._on_lost = session, deadline_s, on_lost

    def _lost(self, step: int, reason: str, elapsed: float, cause: Optional[BaseException]) -> NoReturn:
        log.error("service lost at step %d (%.3f s): %s; holding the arm", step, elapsed, reason)
        self._on_lost()
        raise ServerLostError(step, reason, elapsed) from cause

    def _call(self, fn: Callable[[StepInput], StepReply], inp: StepInput) -> StepReply:
        t0 = time.perf_counter()
        try:
            res = fn(inp)
        except Exception as exc:  # any failure of the call: no fresh answer for this step, so hold
            self._lost(inp.step_index, f"{type(exc).__name__}: {exc}", time.perf_counter() - t0, exc)
        elapsed = time.perf_counter() - t0
        if elapsed > self._deadline_s:
            reason = f"answered after {elapsed:.3f} s, over the {self._deadline_s:g} s step deadline"
            self._lost(inp.step_index, reason, elapsed, None)
        return res

    def step(self, inp: StepInput, /) -> StepReply:
        return self._call(self._session.step, inp)

    def observe(self, inp: StepInput, /) -> StepReply:
        return self._call(self._session.observe, inp)

    def close(self) -> None:
        self._session.close()


class DeadlineClient:
    """An :class:`~atlasvla_client.protocol.EpisodeClient` whose step sessions enforce ``deadline_s`` per call
    and run ``on_lost`` (the arm's hold) before raising :class:`ServerLostError` (module docstring).

    ``step_client``: the client the step sessions are opened on (default ``client``). Give one whose per-call
    wait is ``deadline_s`` (a ``PolicyClient(timeout_s=deadline_s)``), so a call that hangs is cut off at the
    deadline too, while ``client`` keeps a longer timeout for StartEpisode and EndEpisode."""

    def __init__(
        self,
        client: EpisodeClient,
        deadline_s: float,
        on_lost: Callable[[], Any],
        step_client: Optional[EpisodeClient] = None,
    ) -> None:
        if not (np.isfinite(deadline_s) and deadline_s > 0):
            raise BridgeInputError("step_deadline", f"must be finite and > 0 seconds, got {deadline_s}")
        self._client, self.deadline_s, self._on_lost = client, float(deadline_s), on_lost
        self._step_client = client if step_client is None else step_client
        self.episode_id = ""  # of the latest StartEpisode

    def start_episode(
        self, instruction: str, intrinsics: Any, hand_to_camera: Any, robot_id: str = "", seed: int = 0
    ) -> EpisodeHandle:
        ep = self._client.start_episode(instruction, intrinsics, hand_to_camera, robot_id=robot_id, seed=seed)
        self.episode_id = str(ep.episode_id)
        return ep

    def stream(self, episode_id: str) -> EpisodeSession:
        return _DeadlineSession(self._step_client.stream(episode_id), self.deadline_s, self._on_lost)

    def end_episode(self, episode_id: str, success: Optional[bool] = None) -> object:
        return self._client.end_episode(episode_id, success=success)


@dataclass
class LeRobotEpisodeResult:
    """One episode on a LeRobot robot. ``steps``: actions sent (holds excluded); ``latencies``: client round trip
    of every step / observe call, ms; ``server_lost``: the :class:`ServerLostError` message when the service was
    lost (the arm was held), else None; ``safety``: :meth:`SafetyEvents.as_dict`; ``wall_s``: seconds."""

    instruction: str
    success: bool = False
    steps: int = 0
    max_steps: int = 0
    latencies: List[float] = field(default_factory=list)
    server_latencies: List[float] = field(default_factory=list)
    inference_steps: List[int] = field(default_factory=list)
    episode_id: str = ""
    failed_early: bool = False
    server_lost: Optional[str] = None
    safety: Dict[str, Any] = field(default_factory=dict)
    wall_s: float = 0.0
    recorded_episode: Optional[int] = None  # the LeRobotDataset episode index, when recording

    def to_json(self) -> Dict[str, Any]:
        return {
            "instruction": self.instruction,
            "success": bool(self.success),
            "steps": int(self.steps),
            "max_steps": int(self.max_steps),
            "inferences": len(self.inference_steps),
            "latency_ms": latency_summary(self.latencies) if self.latencies else {},
            "server_latency_ms": latency_summary(self.server_latencies) if self.server_latencies else {},
            "episode_id": self.episode_id,
            "failed_early": bool(self.failed_early),
            "server_lost": self.server_lost,
            "safety": self.safety,
            "wall_s": round(float(self.wall_s), 3),
            "recorded_episode": self.recorded_episode,
        }


def run_lerobot_episode(
    client: EpisodeClient,
    env: LeRobotArmEnv,
    executor: "ActionChunkExecutor",
    *,
    max_steps: int,
    deadline_s: float,
    seed: int = 0,
    robot_id: str = "lerobot",
    send_depth: bool = True,
    step_client: Optional[EpisodeClient] = None,
    judge: Optional[Callable[[LeRobotEpisodeResult], bool]] = None,
) -> LeRobotEpisodeResult:
    """One episode on the connected robot behind ``env`` through ``client`` (the shared loop, the executor's
    actions, every step's service call within ``deadline_s``, on ``step_client`` when given: see
    :class:`DeadlineClient`). A lost service is not raised: the arm was held and the result's ``server_lost``
    says why (the caller decides what to do next). Other errors propagate. ``judge``: decides the episode's
    success after it ran (an operator's answer on a real arm, which cannot tell); it is recorded with it."""
    t0 = time.perf_counter()
    executor.reset()
    result = LeRobotEpisodeResult(instruction=env.instruction, max_steps=int(max_steps))
    obs = env.observe()
    guarded = DeadlineClient(client, deadline_s, env.hold, step_client)
    try:
        loop = drive_episode(
            guarded,
            env,
            executor,
            obs,
            seed=int(seed),
            robot_id=robot_id,
            max_steps=int(max_steps),
            send_depth=send_depth,
            failed=lambda o: bool(o["failed"]),
        )
    except ServerLostError as exc:
        result.server_lost, result.episode_id = str(exc), guarded.episode_id
    else:
        result.success, result.episode_id, result.failed_early = loop.success, loop.episode_id, loop.failed_early
        result.latencies, result.server_latencies = loop.latencies, loop.server_latencies
        result.inference_steps = loop.inference_steps
    if judge is not None:
        result.success = bool(judge(result))
    if env.recorder is not None:
        result.recorded_episode = env.recorder.end_episode(result.success)
    result.steps = env.steps
    result.safety = env.events.as_dict()
    result.wall_s = time.perf_counter() - t0
    return result
