"""pybullet Franka Panda tabletop environment with a wrist (eye-in-hand) camera.

Frames and conventions (they match ``proto/atlasvla/v1/policy.proto``):

* **Base frame** = pybullet world frame. The robot base sits at the origin and the table top is the
  plane ``z = 0`` (``TABLE_Z``), so every pose reported here is already in the robot base frame.
* **End-effector frame** = ``panda_grasptarget`` (link 11): origin between the finger tips, 0.105 m
  along the hand's z axis from the flange, same orientation as ``panda_hand`` (x: across the hand
  towards the camera side, y: finger sliding axis, z: approach direction). ``obs["ee_pose"]`` is this
  frame's pose in the base frame, a 4x4 matrix.
* **Camera frame** = OpenCV (x right, y down, z forward). The camera is fixed on the hand: 6 cm off
  the approach axis along hand +x and 2.5 cm in front of the flange plane (a camera exactly in the
  flange plane makes TinyRenderer stall for seconds), pitched 10 degrees towards the fingers.
  ``env.hand_to_camera`` (T_h2e) is the camera pose in the end-effector frame, so the camera pose in
  the base frame is ``T_ex = ee_pose @ hand_to_camera`` and a base-frame point ``X`` projects as
  ``x_c = inv(T_ex) @ X``, ``u = fx * x_c/z_c + cx``, ``v = fy * y_c/z_c + cy``.
* **Actions** (ACTION_MODE_DELTA_EE), 7 values per control step: ``(dx, dy, dz)`` metres in the base
  frame, ``(drx, dry, drz)`` a base-frame rotation vector applied as ``R_next = Exp(dr) @ R_current``,
  then the gripper command (0 = open, 1 = close; thresholded at 0.5). Translations are clipped per
  axis to ``max_translation_step`` and rotations to ``max_rotation_step`` radians; the target is
  clamped to a workspace box above the table; inverse kinematics turns it into joint targets that
  position control tracks over ``substeps`` physics steps (240 Hz) per control step.
* **Gripper state** in [0, 1]: 0 = fully open (8 cm), 1 = fully closed.
* **Depth**: float32 metres along the optical axis (z in the camera frame), from the z-buffer as
  ``far * near / (far - (far - near) * zbuf)``.

Every env owns its own pybullet physics client (``p.DIRECT``), so several can live in one process.
"""

from __future__ import annotations

import contextlib
import logging
import math
import os
import sys
import time
from typing import TYPE_CHECKING, Any, Iterator, List, Optional, Tuple, Union

import numpy as np
import pybullet_data

from atlasvla_client.camera import CameraIntrinsics

from .geometry import invert_pose, matrix_to_quat, pose_matrix, quat_to_matrix, rot_x, so3_exp, so3_log

if TYPE_CHECKING:
    from .tasks import Task


def _c_fflush() -> None:
    """Flush C stdio buffers, so what C code printed lands before a file descriptor is swapped."""
    import ctypes

    try:
        ctypes.CDLL(None).fflush(None)
    except (OSError, AttributeError):  # no C library handle on this platform: nothing buffered to flush
        return


@contextlib.contextmanager
def _quiet_c_stdout() -> Iterator[None]:
    """Silence what pybullet's C code prints ("pybullet build time" on stderr, "argv[0]=" on stdout)."""
    saved: List[Tuple[int, int]] = []
    try:
        for stream in (sys.stdout, sys.stderr):
            try:
                stream.flush()
                fd = stream.fileno()
            except (AttributeError, OSError, ValueError):  # replaced / captured stream: leave it
                continue
            saved.append((fd, os.dup(fd)))
        with open(os.devnull, "w") as devnull:
            for fd, _ in saved:
                os.dup2(devnull.fileno(), fd)
        yield
    finally:
        _c_fflush()
        for fd, copy in saved:
            os.dup2(copy, fd)
            os.close(copy)


with _quiet_c_stdout():
    import pybullet as p
    from pybullet_utils import bullet_client  # type: ignore[import-untyped]  # pybullet ships no type hints

log = logging.getLogger(__name__)

__all__ = [
    "CameraIntrinsics",
    "PandaTabletopEnv",
    "RenderTimeoutError",
    "TABLE_Z",
    "HAND_LINK",
    "EE_LINK",
    "FINGER_JOINTS",
    "ARM_JOINTS",
]

TABLE_Z = 0.0  # table top height in the base frame
HAND_LINK = 8  # panda_hand
EE_LINK = 11  # panda_grasptarget: the reported end-effector frame
FINGER_JOINTS = (9, 10)
ARM_JOINTS = tuple(range(7))
HAND_TO_EE_Z = 0.105  # panda_grasptarget is 0.105 m along hand z from the flange
FINGER_MAX = 0.04  # per finger; fully open = 8 cm
ARM_FORCES = (87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0)
HOME_JOINTS = (0.0, -0.45, 0.0, -2.2, 0.0, 1.75, math.pi / 4)
# Gripper pointing straight down, hand x along base +x (the camera side faces away from the robot).
DOWN = np.diag([1.0, -1.0, -1.0])
# Reachable box for the end-effector target (base frame, metres).
WORKSPACE_LOW = np.array([0.20, -0.50, TABLE_Z + 0.012])
WORKSPACE_HIGH = np.array([0.80, 0.50, TABLE_Z + 0.65])


class RenderTimeoutError(RuntimeError):
    """A wrist frame took longer than ``render_time_limit_s`` to render."""

    def __init__(self, seconds: float, limit: float, width: int, height: int):
        super().__init__(
            f"wrist frame {width}x{height} took {seconds:.3f}s to render, over the {limit:.3f}s limit "
            "(TinyRenderer stalls when the camera sits in a mesh face's plane; check the camera mount, "
            "or raise render_time_limit_s / use on_slow_render='warn')"
        )
        self.seconds, self.limit = seconds, limit


def default_hand_to_camera(offset_x: float = 0.06, flange_offset: float = 0.025, pitch_deg: float = 10.0) -> np.ndarray:
    """Camera pose in the end-effector (panda_grasptarget) frame.

    Camera axes in the hand frame before the pitch: x_cam = y_hand, y_cam = -x_hand, z_cam = z_hand
    (image "up" points along hand +x, away from the fingers). Then it is pitched by ``pitch_deg``
    about its own x axis so the optical axis leans towards the fingers.
    """
    R0 = np.stack([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]], axis=1)
    R = R0 @ rot_x(-math.radians(pitch_deg))
    t = np.array([offset_x, 0.0, flange_offset - HAND_TO_EE_Z])
    return pose_matrix(R, t)


# OpenCV camera -> OpenGL camera (y up, looking along -z)
_CV_TO_GL = np.diag([1.0, -1.0, -1.0, 1.0])


class PandaTabletopEnv:
    """Franka Panda on a table with a wrist camera; tasks (see ``tasks.py``) populate the scene.

    ``reset(seed, task=...) -> obs`` and ``step(action7) -> obs``. The observation dict holds:
    ``rgb`` uint8 [H,W,3] and ``depth`` float32 [H,W] (None when ``render_wrist=False``), ``ee_pose``
    float64 [4,4], ``gripper`` float in [0,1], ``joints`` float64 [7], ``step`` int, ``success`` bool,
    ``instruction`` str and ``state`` (privileged simulator state for experts and success checks;
    a policy must not use it).
    """

    PHYSICS_HZ = 240

    def __init__(
        self,
        task: Union[str, Any, None] = None,
        image_size: int = 224,
        *,
        width: Optional[int] = None,
        height: Optional[int] = None,
        render_wrist: bool = True,
        fov_deg: float = 60.0,
        near: float = 0.01,
        far: float = 3.0,
        hand_to_camera: Optional[np.ndarray] = None,
        control_dt: float = 0.1,
        max_translation_step: float = 0.05,
        max_rotation_step: float = 0.25,
        render_time_limit_s: float = 2.0,
        on_slow_render: str = "raise",
        third_person_size: tuple = (320, 240),
    ):
        if on_slow_render not in ("raise", "warn"):
            raise ValueError("on_slow_render must be 'raise' or 'warn'")
        w = int(width or image_size)
        h = int(height or image_size)
        self._intrinsics = CameraIntrinsics.from_vertical_fov(fov_deg, w, h)
        self._fov, self._near, self._far = float(fov_deg), float(near), float(far)
        self._T_h2e = np.array(default_hand_to_camera() if hand_to_camera is None else hand_to_camera, dtype=np.float64)
        self.render_wrist_enabled = bool(render_wrist)
        self.control_dt = float(control_dt)
        self.substeps = max(1, int(round(self.control_dt * self.PHYSICS_HZ)))
        self.max_translation_step = float(max_translation_step)
        self.max_rotation_step = float(max_rotation_step)
        self.render_time_limit_s = float(render_time_limit_s)
        self.on_slow_render = on_slow_render
        self.third_person_size = tuple(third_person_size)
        self.render_times: list[float] = []  # seconds per wrist frame, since the last reset
        self.slow_frames = 0

        self._default_task = task
        self.task: Optional[Task] = None
        self.seed: Optional[int] = None
        self.rng = np.random.default_rng(0)
        self.step_count = 0
        self.objects: dict[str, int] = {}
        self._proj = p.computeProjectionMatrixFOV(self._fov, w / h, self._near, self._far)

        with _quiet_c_stdout():
            self._p = bullet_client.BulletClient(connection_mode=p.DIRECT)
            self._kin = bullet_client.BulletClient(connection_mode=p.DIRECT)  # kinematics only
        self._kin.setAdditionalSearchPath(pybullet_data.getDataPath())
        self._kin_robot = self._kin.loadURDF("franka_panda/panda.urdf", [0, 0, 0], useFixedBase=True)
        self._p.setAdditionalSearchPath(pybullet_data.getDataPath())
        self._gripper_cmd = 0.0
        self._closed = False

    # ------------------------------------------------------------------ properties
    @property
    def client_id(self) -> int:
        return self._p._client

    @property
    def bullet(self):
        """The env's pybullet client (``pybullet_utils.bullet_client.BulletClient``)."""
        return self._p

    @property
    def intrinsics(self) -> CameraIntrinsics:
        return self._intrinsics

    @property
    def hand_to_camera(self) -> np.ndarray:
        """T_h2e: 4x4 camera pose (OpenCV axes) in the end-effector frame."""
        return self._T_h2e.copy()

    @property
    def image_size(self) -> tuple:
        return (self._intrinsics.height, self._intrinsics.width)

    @property
    def instruction(self) -> str:
        return "" if self.task is None else self.task.instruction

    @property
    def robot(self) -> int:
        return self._robot

    # ------------------------------------------------------------------ scene
    def _build(self) -> None:
        P = self._p
        P.resetSimulation()
        P.setGravity(0, 0, -9.81)
        P.setTimeStep(1.0 / self.PHYSICS_HZ)
        P.loadURDF("plane.urdf", [0, 0, TABLE_Z - 0.625])
        self._table = P.loadURDF("table/table.urdf", [0.5, 0, TABLE_Z - 0.625], useFixedBase=True)
        self._robot = P.loadURDF(
            "franka_panda/panda.urdf", [0, 0, 0], useFixedBase=True, flags=p.URDF_USE_SELF_COLLISION_EXCLUDE_PARENT
        )
        self._ndof = sum(
            1 for j in range(P.getNumJoints(self._robot)) if P.getJointInfo(self._robot, j)[2] != p.JOINT_FIXED
        )
        infos = [P.getJointInfo(self._robot, j) for j in (*ARM_JOINTS, *FINGER_JOINTS)]
        self._ll = [i[8] for i in infos]
        self._ul = [i[9] for i in infos]
        self._jr = [hi - lo for lo, hi in zip(self._ll, self._ul)]
        for f in FINGER_JOINTS:
            P.changeDynamics(self._robot, f, lateralFriction=2.0, spinningFriction=0.01)

    def add_cube(self, name: str, xy, yaw: float = 0.0, color=(0.9, 0.1, 0.1, 1.0), size: float = 0.05) -> int:
        """A graspable cube resting on the table (``cube_small.urdf`` is 5 cm)."""
        scale = size / 0.05
        quat = self._p.getQuaternionFromEuler([0, 0, yaw])
        body = self._p.loadURDF("cube_small.urdf", [xy[0], xy[1], TABLE_Z + size / 2], quat, globalScaling=scale)
        self._p.changeVisualShape(body, -1, rgbaColor=list(color))
        self._p.changeDynamics(body, -1, lateralFriction=2.0)
        self.objects[name] = body
        return body

    def add_tray(self, name: str, xy, color=(0.15, 0.55, 0.2, 1.0), scale: float = 0.5) -> int:
        """A fixed open container (``tray/traybox.urdf``; at scale 0.5 its floor is 0.3 m square)."""
        body = self._p.loadURDF("tray/traybox.urdf", [xy[0], xy[1], TABLE_Z], globalScaling=scale, useFixedBase=True)
        self._p.changeVisualShape(body, -1, rgbaColor=list(color))
        self.objects[name] = body
        return body

    def object_pose(self, name: str) -> np.ndarray:
        pos, orn = self._p.getBasePositionAndOrientation(self.objects[name])
        return pose_matrix(quat_to_matrix(orn), pos)

    def object_position(self, name: str) -> np.ndarray:
        return np.array(self._p.getBasePositionAndOrientation(self.objects[name])[0])

    def in_contact(self, a: int, b: int) -> bool:
        return len(self._p.getContactPoints(bodyA=a, bodyB=b)) > 0

    def touching_fingers(self, name: str) -> int:
        """How many of the two fingers touch the object (0, 1 or 2)."""
        body = self.objects[name]
        return sum(1 for f in FINGER_JOINTS if self._p.getContactPoints(bodyA=self._robot, bodyB=body, linkIndexA=f))

    def touching_robot(self, name: str) -> bool:
        return self.in_contact(self._robot, self.objects[name])

    # ------------------------------------------------------------------ robot state
    def ee_pose(self) -> np.ndarray:
        ls = self._p.getLinkState(self._robot, EE_LINK, computeForwardKinematics=True)
        return pose_matrix(quat_to_matrix(ls[5]), ls[4])

    def camera_pose(self) -> np.ndarray:
        """T_ex: camera pose (OpenCV axes) in the base frame = ee_pose @ hand_to_camera."""
        return self.ee_pose() @ self._T_h2e

    def joint_positions(self) -> np.ndarray:
        return np.array([s[0] for s in self._p.getJointStates(self._robot, ARM_JOINTS)])

    def gripper_state(self) -> float:
        w = sum(s[0] for s in self._p.getJointStates(self._robot, FINGER_JOINTS))
        return float(np.clip(1.0 - w / (2 * FINGER_MAX), 0.0, 1.0))

    def _ik(self, pos, R, q_start=None) -> np.ndarray:
        """Joint angles putting the EE at (pos, R). pybullet's solver converges only when restarted
        from its own answer, so it runs on a kinematic copy of the arm (a second physics client)
        until the pose error is below 0.1 mm / 1 mrad; the null space leans towards HOME_JOINTS."""
        K = self._kin
        q = self.joint_positions() if q_start is None else np.asarray(q_start, dtype=np.float64)
        target_pos = list(map(float, pos))
        target_quat = list(map(float, matrix_to_quat(R)))
        rest = list(HOME_JOINTS) + [FINGER_MAX, FINGER_MAX]
        for _ in range(6):
            for j, v in zip(ARM_JOINTS, q):
                K.resetJointState(self._kin_robot, j, float(v))
            sol = K.calculateInverseKinematics(
                self._kin_robot,
                EE_LINK,
                target_pos,
                target_quat,
                lowerLimits=self._ll,
                upperLimits=self._ul,
                jointRanges=self._jr,
                restPoses=rest,
                maxNumIterations=10,
                residualThreshold=1e-6,
            )
            q = np.clip(np.array(sol[:7]), self._ll[:7], self._ul[:7])
            for j, v in zip(ARM_JOINTS, q):
                K.resetJointState(self._kin_robot, j, float(v))
            ls = K.getLinkState(self._kin_robot, EE_LINK, computeForwardKinematics=True)
            if (
                np.linalg.norm(np.array(ls[4]) - pos) < 1e-4
                and np.linalg.norm(so3_log(quat_to_matrix(ls[5]) @ np.asarray(R).T)) < 1e-3
            ):
                break
        return q

    def set_joint_positions(self, q, fingers: float = FINGER_MAX) -> None:
        for j, v in zip(ARM_JOINTS, q):
            self._p.resetJointState(self._robot, j, float(v))
        for f in FINGER_JOINTS:
            self._p.resetJointState(self._robot, f, float(fingers))
        self.apply_arm(np.asarray(q, dtype=np.float64))
        self._apply_gripper(0.0)

    def teleport_ee(self, pos, R=DOWN) -> None:
        """Place the arm (kinematically, zero velocity) so the EE is at ``pos`` with rotation ``R``."""
        self.set_joint_positions(self._ik(pos, R, q_start=HOME_JOINTS))

    def apply_arm(self, q) -> None:
        """Command the 7 arm joints to positions q (radians; position control, the arm's forces), for the next
        simulation steps (the simulated LeRobot robot's joint-space actions go through here)."""
        self._p.setJointMotorControlArray(
            self._robot,
            ARM_JOINTS,
            p.POSITION_CONTROL,
            targetPositions=list(map(float, q)),
            forces=list(ARM_FORCES),
            positionGains=[0.3] * 7,
            velocityGains=[1.0] * 7,
        )

    def _apply_gripper(self, cmd: float) -> None:
        target = 0.0 if cmd >= 0.5 else FINGER_MAX
        for f in FINGER_JOINTS:
            self._p.setJointMotorControl2(
                self._robot, f, p.POSITION_CONTROL, targetPosition=target, force=40.0, maxVelocity=0.3
            )

    # ------------------------------------------------------------------ lookahead
    @contextlib.contextmanager
    def lookahead(self) -> Iterator["PandaTabletopEnv"]:
        """Try steps and return: inside the ``with``, ``step`` advances a scratch copy of the episode
        (no wrist rendering); on exit the physics (pybullet ``saveState``/``restoreState``: positions
        and velocities), the task's bookkeeping, the step counter and the gripper command are put
        back, and the episode goes on as if the lookahead had never run, up to one thing: pybullet
        does not restore its contact solver's warm start, so where bodies touch (a cube resting on the
        table, a grasp) the continuation differs from one without the lookahead by micrometres, which
        a grasp can grow to millimetres. Used to label a state with the expert's own plan from it
        (``atlasvla collect --policy --chunk-labels``)."""
        import copy

        if self.task is None:
            raise RuntimeError("lookahead() before reset()")
        state = self._p.saveState()
        saved = (
            copy.deepcopy(self.task),
            self.step_count,
            self._gripper_cmd,
            self.render_wrist_enabled,
            list(self.render_times),
            self.slow_frames,
        )
        self.render_wrist_enabled = False
        try:
            yield self
        finally:
            self._p.restoreState(stateId=state)
            self._p.removeState(state)
            (self.task, self.step_count, self._gripper_cmd, self.render_wrist_enabled, self.render_times,
             self.slow_frames) = saved  # fmt: skip
            self._apply_gripper(self._gripper_cmd)

    # ------------------------------------------------------------------ episode API
    def reset(self, seed: int = 0, task: Union[str, Any, None] = None) -> dict:
        """Start an episode: rebuild the scene, let the task lay it out (seeded), return the first obs."""
        from .tasks import make_task  # local: tasks imports this module

        if self._closed:
            raise RuntimeError("env is closed")
        task = task if task is not None else self._default_task
        if task is None:
            raise ValueError("no task: pass task= to reset() or to the constructor")
        task_obj = make_task(task) if isinstance(task, str) else task
        self.task = task_obj
        self.objects = {}
        self._build()  # a fresh world each episode: nothing leaks from the previous one
        self.seed = int(seed)
        self.rng = np.random.default_rng(self.seed)
        self.step_count = 0
        self.render_times = []
        self.slow_frames = 0
        self._gripper_cmd = 0.0
        self.set_joint_positions(HOME_JOINTS)
        task_obj.reset(self, self.rng)  # places objects, may move the arm to its start pose
        # let objects settle with the arm holding still
        self._hold_q = self.joint_positions()
        self.apply_arm(self._hold_q)
        for _ in range(24):
            self._p.stepSimulation()
        task_obj.update(self)
        return self.observe()

    def step(self, action) -> dict:
        """Apply one DELTA_EE action (7 values), advance ``control_dt`` seconds, return the obs."""
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        if a.shape[0] != 7 or not np.all(np.isfinite(a)):
            raise ValueError(f"action must be 7 finite values, got {action!r}")
        dpos = np.clip(a[:3], -self.max_translation_step, self.max_translation_step)
        drot = a[3:6]
        n = float(np.linalg.norm(drot))
        if n > self.max_rotation_step:
            drot = drot * (self.max_rotation_step / n)
        self._gripper_cmd = 1.0 if a[6] >= 0.5 else 0.0

        T = self.ee_pose()
        pos = np.clip(T[:3, 3] + dpos, WORKSPACE_LOW, WORKSPACE_HIGH)
        R = so3_exp(drot) @ T[:3, :3]
        q0 = self.joint_positions()
        q1 = self._ik(pos, R)
        ramp = max(1, int(self.substeps * 2 / 3))
        self._apply_gripper(self._gripper_cmd)
        for i in range(self.substeps):
            alpha = min(1.0, (i + 1) / ramp)
            self.apply_arm(q0 + alpha * (q1 - q0))
            self._p.stepSimulation()
        self.step_count += 1
        if self.task is None:
            raise RuntimeError("step() before reset()")
        self.task.update(self)
        return self.observe()

    def observe(self) -> dict:
        rgb = depth = None
        if self.render_wrist_enabled:
            rgb, depth = self.render_wrist()
        return dict(
            rgb=rgb,
            depth=depth,
            ee_pose=self.ee_pose(),
            gripper=self.gripper_state(),
            joints=self.joint_positions(),
            step=self.step_count,
            success=self.success(),
            instruction=self.instruction,
            state=self.privileged_state(),
        )

    def success(self) -> bool:
        return bool(self.task is not None and self.task.success(self))

    def privileged_state(self) -> dict:
        """Simulator ground truth (object poses, task bookkeeping). For experts and metrics only."""
        objs = {}
        for name, body in self.objects.items():
            pos, orn = self._p.getBasePositionAndOrientation(body)
            objs[name] = dict(position=np.array(pos), quat=np.array(orn))
        held = {name: self.touching_fingers(name) == 2 for name in objs}
        return dict(
            objects=objs,
            held=held,
            gripper_command=self._gripper_cmd,
            task=self.task.state() if self.task is not None else {},
        )

    # ------------------------------------------------------------------ rendering
    def render_wrist(self) -> tuple:
        """Render the wrist camera: (rgb uint8 [H,W,3], depth float32 metres [H,W])."""
        K = self._intrinsics
        view = _CV_TO_GL @ invert_pose(self.camera_pose())
        t0 = time.perf_counter()
        _, _, rgba, zbuf, _ = self._p.getCameraImage(
            K.width,
            K.height,
            view.T.reshape(-1).tolist(),
            self._proj,
            renderer=p.ER_TINY_RENDERER,
            flags=p.ER_NO_SEGMENTATION_MASK,
            shadow=0,
        )
        dt = time.perf_counter() - t0
        self.render_times.append(dt)
        if dt > self.render_time_limit_s:
            self.slow_frames += 1
            if self.on_slow_render == "raise":
                raise RenderTimeoutError(dt, self.render_time_limit_s, K.width, K.height)
            log.warning(
                "slow wrist frame: %.3fs (limit %.3fs) at step %d", dt, self.render_time_limit_s, self.step_count
            )
        rgb = np.asarray(rgba, dtype=np.uint8).reshape(K.height, K.width, 4)[..., :3].copy()
        zb = np.asarray(zbuf, dtype=np.float32).reshape(K.height, K.width)
        depth = (self._far * self._near / (self._far - (self._far - self._near) * zb)).astype(np.float32)
        return rgb, depth

    def wrist_segmentation(self) -> np.ndarray:
        """Body-id segmentation of the wrist view, int32 [H,W] (-1 = nothing). For tests/analysis."""
        K = self._intrinsics
        view = _CV_TO_GL @ invert_pose(self.camera_pose())
        _, _, _, _, seg = self._p.getCameraImage(
            K.width, K.height, view.T.reshape(-1).tolist(), self._proj, renderer=p.ER_TINY_RENDERER, shadow=0
        )
        seg = np.asarray(seg, dtype=np.int32).reshape(K.height, K.width)
        return np.where(seg >= 0, seg & ((1 << 24) - 1), -1)

    def visible_pixels(self, name: str) -> int:
        """How many wrist-camera pixels show object ``name``."""
        return int(np.count_nonzero(self.wrist_segmentation() == self.objects[name]))

    def third_person_rgb(self, width: Optional[int] = None, height: Optional[int] = None) -> np.ndarray:
        """A fixed over-the-shoulder view of the scene, uint8 [H,W,3] (for videos)."""
        w = int(width or self.third_person_size[0])
        h = int(height or self.third_person_size[1])
        view = self._p.computeViewMatrixFromYawPitchRoll(
            cameraTargetPosition=[0.45, 0.0, 0.05], distance=1.25, yaw=60, pitch=-35, roll=0, upAxisIndex=2
        )
        proj = self._p.computeProjectionMatrixFOV(55, w / h, 0.05, 5.0)
        _, _, rgba, _, _ = self._p.getCameraImage(
            w, h, view, proj, renderer=p.ER_TINY_RENDERER, flags=p.ER_NO_SEGMENTATION_MASK, shadow=0
        )
        return np.asarray(rgba, dtype=np.uint8).reshape(h, w, 4)[..., :3].copy()

    # ------------------------------------------------------------------ lifetime
    def close(self) -> None:
        if not self._closed:
            self._closed = True
            for client in (self._p, self._kin):
                try:
                    client.disconnect()
                except p.error as exc:  # the physics server is already gone
                    log.debug("pybullet client already disconnected: %s", exc)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def __del__(self):
        try:
            self.close()
        except Exception:  # a finalizer must not raise (e.g. at interpreter exit, or after a failed __init__)
            pass
