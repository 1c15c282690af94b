"""A LIBERO task as the policy service sees a robot: wrist RGB-D, exact intrinsics, T_h2e, base-frame poses.

API (stable; the bridge, the scripted expert and the dataset converter use it)::

    env = LiberoEnv("libero_object", task_id=0, image_size=128)   # segmentation=True adds masks
    obs = env.reset(0)                 # official initial state 0 (or reset(state) with a flat MuJoCo state)
    obs = env.settle(10)               # no-op steps, gripper open, for objects to come to rest
    obs = env.step(delta_ee_action)    # [dx dy dz drx dry drz gripper]: metres / rotation vector, base frame
    obs = env.step_osc(osc_action)     # LIBERO's own normalised OSC_POSE action [7] in [-1, 1]
    obs = env.set_state(flat_state)    # any flat MuJoCo state (e.g. from an official demonstration)
    env.get_state(); env.success(); env.observation(); env.close()
    env.reset_sampled_layout(seed)     # a layout from the task's own placement sampler (scripted demonstrations)
    env.robosuite_env, env.sim         # privileged handles (reset_sampled_layout rebuilds the sim)
    env.intrinsics                     # CameraIntrinsics(fx, fy, cx, cy, width, height), pixels
    env.hand_to_camera                 # T_h2e: 4x4, camera pose (OpenCV axes) in the end-effector frame
    env.base_pose                      # robot base pose in the MuJoCo world frame
    env.instruction, env.task_name, env.num_init_states, env.init_states(), env.control_dt
    env.object_names(), env.object_pose(name), env.object_bounds(name), env.object_mask(name, seg)
    env.third_person_rgb()             # LIBERO's agentview camera, upright

``observation()`` (also what reset / step return) is a dict:

``rgb``
    uint8 ``[H, W, 3]``, row 0 = top of the image. MuJoCo renders bottom-up (OpenGL); the wrapper flips
    the rows, after which a camera-frame point projects with :attr:`intrinsics` onto the pixel that sees it.
``depth``
    float32 ``[H, W]`` metres along the optical axis (camera-frame z), same rows as ``rgb``. MuJoCo's
    normalised depth ``d`` becomes ``near / (1 - d (1 - near / far))`` with ``near = znear * extent`` and
    ``far = zfar * extent`` of the model (robosuite's ``get_real_depth_map``).
``ee_pose``
    float64 4x4, the end-effector frame in the robot BASE frame: the OSC controller's frame
    (``gripper0_grip_site``: between the fingertips, z along the fingers), so DELTA_EE translations move
    exactly this point and rotations turn about it.
``gripper``
    opening in [0, 1]: 0 = fully open, 1 = fully closed (from the two finger joints and their ranges).
``joints``
    float64 ``[7]``, arm joint angles, radians.
``step``, ``success``, ``instruction``; ``segmentation`` int32 ``[H, W]`` geom ids (-1 none) when the env
was made with ``segmentation=True``.

Intrinsics: ``fx = fy = H / (2 tan(fovy / 2))`` from the MuJoCo camera's vertical field of view,
``cx = W / 2``, ``cy = H / 2`` in the service's pixel convention (pixel (r, c) covers ``[c, c+1) x [r, r+1)``).
Camera axes: MuJoCo cameras look down their -z with +y up; OpenCV's frame (+x right, +y down, +z forward)
is the MuJoCo camera frame turned by ``diag(1, -1, -1)``. ``hand_to_camera = inv(T_world_ee) @
T_world_camera``, constant because the camera is mounted on the hand, so ``ee_pose @ hand_to_camera`` is
the camera pose in the base frame at every step.

LIBERO and robosuite are imported when the first env is built, never at module import.
"""

from __future__ import annotations

import os
from typing import Any, Dict, List, Optional, Sequence, Tuple, Union

import numpy as np

from atlasvla_client.camera import CameraIntrinsics

from .actions import OscPoseMapping

__all__ = [
    "CAMERA",
    "CameraIntrinsics",
    "LiberoEnv",
    "SUITES",
    "mujoco_to_opencv",
    "rigid_inverse",
]

#: The wrist camera of LIBERO's Panda.
CAMERA = "robot0_eye_in_hand"

#: The LIBERO suites the benchmark package ships.
SUITES = ("libero_spatial", "libero_object", "libero_goal", "libero_10", "libero_90")

#: No-op OSC_POSE action with the gripper opening (LIBERO's "dummy action").
NOOP_OSC = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0])

_MJ_TO_CV = np.diag([1.0, -1.0, -1.0])


def rigid_inverse(T: Any) -> np.ndarray:
    """Inverse of a rigid 4x4 transform."""
    T = np.asarray(T, dtype=np.float64)
    out = np.eye(4)
    out[:3, :3] = T[:3, :3].T
    out[:3, 3] = -T[:3, :3].T @ T[:3, 3]
    return out


def _pose(pos: Any, rot: Any) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = np.asarray(rot, dtype=np.float64).reshape(3, 3)
    T[:3, 3] = np.asarray(pos, dtype=np.float64).reshape(3)
    return T


def mujoco_to_opencv(T_world_mjcam: Any) -> np.ndarray:
    """A MuJoCo camera pose (looking down -z, +y up) -> the same camera with OpenCV axes."""
    T = np.array(T_world_mjcam, dtype=np.float64)
    T[:3, :3] = T[:3, :3] @ _MJ_TO_CV
    return T


def _benchmark(suite: str, task_order_index: int = 0) -> Any:
    from libero.libero import benchmark

    suites = benchmark.get_benchmark_dict()
    if suite not in suites:
        raise ValueError(f"unknown LIBERO suite {suite!r}; known: {sorted(suites)}")
    return suites[suite](task_order_index)


class LiberoEnv:
    """One task of a LIBERO suite with the wrist camera rendered at ``image_size``.

    Args:
        suite: ``libero_spatial``, ``libero_object``, ``libero_goal``, ``libero_10`` or ``libero_90``.
        task_id: task index in the suite (task order 0, LIBERO's default).
        image_size: wrist image size in pixels, an int (square) or ``(height, width)``.
        segmentation: also render per-geom segmentation (``obs["segmentation"]``); costs a second render.
        camera: the wrist camera's MuJoCo name.
        seed: seed of the env's random generator (LIBERO's evaluation uses 0).
        third_person_size: pixels of :meth:`third_person_rgb` (LIBERO's ``agentview`` camera).
    """

    def __init__(
        self,
        suite: str,
        task_id: int,
        image_size: Union[int, Tuple[int, int]] = 128,
        *,
        segmentation: bool = False,
        camera: str = CAMERA,
        seed: int = 0,
        third_person_size: int = 256,
    ) -> None:
        os.environ.setdefault("MUJOCO_GL", "egl")
        from libero.libero.envs import OffScreenRenderEnv

        self.suite_name = suite
        self.task_id = int(task_id)
        self._benchmark = _benchmark(suite)
        n = int(self._benchmark.get_num_tasks())
        if not 0 <= self.task_id < n:
            raise ValueError(f"{suite} has tasks 0..{n - 1}, got task_id {task_id}")
        self._task = self._benchmark.get_task(self.task_id)
        h, w = (image_size, image_size) if isinstance(image_size, int) else image_size
        self.height, self.width = int(h), int(w)
        self.camera = camera
        self.segmentation_enabled = bool(segmentation)
        self.third_person_size = int(third_person_size)
        kwargs: Dict[str, Any] = dict(
            bddl_file_name=self._benchmark.get_task_bddl_file_path(self.task_id),
            camera_names=[camera],
            camera_heights=self.height,
            camera_widths=self.width,
            camera_depths=True,
            # reset() to an initial state restores the sim in place (see reset); reset_sampled_layout rebuilds it
            hard_reset=False,
        )
        if self.segmentation_enabled:
            kwargs["camera_segmentations"] = "element"
        self._env = OffScreenRenderEnv(**kwargs)
        self._env.seed(int(seed))
        self._init_states: Optional[np.ndarray] = None
        self._obs: Dict[str, Any] = {}
        self.step_count = 0
        self._T_h2e: Optional[np.ndarray] = None
        self._mapping: Optional[OscPoseMapping] = None

    # -- task ------------------------------------------------------------------------------------

    @property
    def instruction(self) -> str:
        """The task's language instruction."""
        return str(self._task.language)

    @property
    def task_name(self) -> str:
        """The task's name (its BDDL file stem)."""
        return str(self._task.name)

    def init_states(self) -> np.ndarray:
        """The official initial states of the task, flat MuJoCo states ``[N, D]``."""
        if self._init_states is None:
            self._init_states = np.asarray(self._benchmark.get_task_init_states(self.task_id))
        return self._init_states

    @property
    def num_init_states(self) -> int:
        """How many official initial states the task has (50 in every suite)."""
        return int(self.init_states().shape[0])

    # -- simulator handles (reset_sampled_layout rebuilds the sim; reset restores it in place) ---

    @property
    def _robo(self) -> Any:
        return self._env.env

    @property
    def _sim(self) -> Any:
        return self._robo.sim

    @property
    def robosuite_env(self) -> Any:
        """The underlying robosuite environment (privileged state for a scripted expert: objects, BDDL goal)."""
        return self._robo

    @property
    def sim(self) -> Any:
        """The MuJoCo sim of the current episode (rebuilt by `reset_sampled_layout`: do not keep it across
        resets)."""
        return self._sim

    def reset_sampled_layout(self, seed: int) -> None:
        """Reset to a layout drawn by the task's own placement sampler from ``seed`` (not an official initial
        state; LIBERO's samplers draw from numpy's global generator, which ``seed`` seeds). Renders nothing:
        ``get_state()`` / ``observation()`` read it.

        A hard reset (the model reloaded, as LIBERO's default): the sampler's draws from ``seed`` are those
        LIBERO makes, so a seed names the same layout it always has."""
        self._env.seed(int(seed))
        robo = self._robo
        robo.hard_reset = True
        try:
            self._env.reset()
        finally:
            robo.hard_reset = False
        self._mapping = None  # the controller is rebuilt with the sim

    @property
    def control_dt(self) -> float:
        """Seconds per control step (0.05: 20 Hz)."""
        return float(self._robo.control_timestep)

    @property
    def base_pose(self) -> np.ndarray:
        """The robot base's pose in the MuJoCo world frame (4x4)."""
        sim = self._sim
        bid = sim.model.body_name2id(self._robo.robots[0].robot_model.root_body)
        return _pose(sim.data.body_xpos[bid], sim.data.body_xmat[bid])

    def _world_ee(self) -> np.ndarray:
        sim = self._sim
        sid = sim.model.site_name2id(self._robo.robots[0].controller.eef_name)
        return _pose(sim.data.site_xpos[sid], sim.data.site_xmat[sid])

    def _world_camera(self) -> np.ndarray:
        sim = self._sim
        cid = sim.model.camera_name2id(self.camera)
        return mujoco_to_opencv(_pose(sim.data.cam_xpos[cid], sim.data.cam_xmat[cid]))

    def _world_to_base(self, T_world: np.ndarray) -> np.ndarray:
        return rigid_inverse(self.base_pose) @ T_world

    # -- camera ----------------------------------------------------------------------------------

    @property
    def intrinsics(self) -> CameraIntrinsics:
        """Pinhole intrinsics of the wrist images (from the camera's fovy and the render size)."""
        sim = self._sim
        fovy = float(sim.model.cam_fovy[sim.model.camera_name2id(self.camera)])
        return CameraIntrinsics.from_vertical_fov(fovy, self.width, self.height)

    @property
    def hand_to_camera(self) -> np.ndarray:
        """T_h2e: the wrist camera's pose (OpenCV axes) in the end-effector frame, 4x4 metres."""
        if self._T_h2e is None:
            self._T_h2e = rigid_inverse(self._world_ee()) @ self._world_camera()
        return self._T_h2e.copy()

    def camera_pose(self) -> np.ndarray:
        """The wrist camera's pose (OpenCV axes) in the base frame, read from the simulator."""
        return self._world_to_base(self._world_camera())

    # -- actions ---------------------------------------------------------------------------------

    @property
    def action_mapping(self) -> OscPoseMapping:
        """DELTA_EE -> OSC_POSE mapping from this env's controller (see :mod:`.actions`)."""
        if self._mapping is None:
            robot = self._robo.robots[0]
            self._mapping = OscPoseMapping.from_controller(robot.controller, self.control_dt, self.base_pose[:3, :3])
        return self._mapping

    # -- episode ---------------------------------------------------------------------------------

    def reset(self, init_state: Union[int, np.ndarray] = 0) -> Dict[str, Any]:
        """Reset to official initial state ``init_state`` (an index) or to a flat MuJoCo state.

        The sim is reset in place (robosuite's ``hard_reset=False``: ~0.2 s instead of ~5 s of reloading the
        model), the grippers' action integrators are zeroed as a rebuilt gripper's are, and the state is set:
        the observation equals a hard reset's exactly, and later steps agree with a freshly built env's as
        closely as two freshly built envs agree with each other (tests/libero/test_env.py)."""
        if isinstance(init_state, (int, np.integer)):
            states = self.init_states()
            if not 0 <= int(init_state) < states.shape[0]:
                raise ValueError(f"task {self.task_id} has initial states 0..{states.shape[0] - 1}, got {init_state}")
            state = states[int(init_state)]
        else:
            state = np.asarray(init_state, dtype=np.float64)
        self._env.reset()
        self._zero_gripper_actions()
        self._mapping = None  # the controller is rebuilt by every reset
        return self.set_state(state)

    def _zero_gripper_actions(self) -> None:
        """robosuite's grippers integrate their commands (``current_action``, which moves by ``speed`` a step
        toward the sign of the command); a model reload starts it at zero, an in-place reset keeps the last
        episode's value. Zero it, as a reload does."""
        for robot in self._robo.robots:
            grippers = robot.gripper.values() if isinstance(robot.gripper, dict) else [robot.gripper]
            for g in grippers:
                if hasattr(g, "current_action"):
                    g.current_action = np.zeros(g.dof)

    def set_state(self, flat_state: Sequence[float] | np.ndarray) -> Dict[str, Any]:
        """Set the flat MuJoCo state (``[time, qpos, qvel]``, as LIBERO's init states and demonstrations
        store it) and return the observation of it. Resets the step counter."""
        self._obs = dict(self._env.set_init_state(np.asarray(flat_state, dtype=np.float64)))
        self.step_count = 0
        self._T_h2e = None
        return self.observation()

    def get_state(self) -> np.ndarray:
        """The current flat MuJoCo state."""
        return np.asarray(self._sim.get_state().flatten(), dtype=np.float64)

    def step(self, action: Sequence[float] | np.ndarray) -> Dict[str, Any]:
        """One control step of a DELTA_EE action (metres / rotation vector in the base frame, gripper 0/1)."""
        return self.step_osc(self.action_mapping.to_osc(action))

    def step_osc(self, osc_action: Sequence[float] | np.ndarray) -> Dict[str, Any]:
        """One control step of LIBERO's normalised OSC_POSE action (7 values in ``[-1, 1]``)."""
        a = np.asarray(osc_action, dtype=np.float64).reshape(-1)
        if a.shape[0] != 7 or not np.all(np.isfinite(a)):
            raise ValueError(f"an OSC_POSE action is 7 finite values, got {osc_action!r}")
        obs, _reward, _done, _info = self._env.step(a)
        self._obs = dict(obs)
        self.step_count += 1
        return self.observation()

    def settle(self, steps: int = 10) -> Dict[str, Any]:
        """``steps`` no-op control steps with the gripper opening (objects drop to rest after a reset).
        The step counter is not advanced: the episode starts after settling."""
        count = self.step_count
        obs = self.observation()
        for _ in range(int(steps)):
            obs = self.step_osc(NOOP_OSC)
        self.step_count = count
        obs["step"] = count
        return obs

    def success(self) -> bool:
        """The task's goal predicate, from the simulator."""
        return bool(self._robo._check_success())

    # -- observation -----------------------------------------------------------------------------

    def gripper_state(self) -> float:
        """Gripper opening in [0, 1]: 0 fully open, 1 fully closed."""
        sim = self._sim
        robot = self._robo.robots[0]
        joints = list(robot.gripper.joints)
        ids = [sim.model.joint_name2id(j) for j in joints]
        q = np.array([sim.data.qpos[sim.model.jnt_qposadr[j]] for j in ids])
        rng = np.array([sim.model.jnt_range[j] for j in ids])
        # the open end of each finger joint is the end of its range farthest from 0
        open_end = np.where(np.abs(rng[:, 1]) >= np.abs(rng[:, 0]), rng[:, 1], rng[:, 0])
        opening = float(np.mean(q / open_end))
        return float(np.clip(1.0 - opening, 0.0, 1.0))

    def joint_positions(self) -> np.ndarray:
        """Arm joint angles, radians ``[7]``."""
        sim = self._sim
        robot = self._robo.robots[0]
        return np.array([sim.data.qpos[i] for i in robot._ref_joint_pos_indexes], dtype=np.float64)

    def ee_pose(self) -> np.ndarray:
        """End-effector pose (the controller's grip site) in the base frame, 4x4."""
        return self._world_to_base(self._world_ee())

    def _depth_metres(self, raw: np.ndarray) -> np.ndarray:
        model = self._sim.model
        extent = float(model.stat.extent)
        near, far = float(model.vis.map.znear) * extent, float(model.vis.map.zfar) * extent
        d = np.asarray(raw, dtype=np.float64).reshape(self.height, self.width)
        return (near / (1.0 - d * (1.0 - near / far)))[::-1].astype(np.float32)

    def observation(self) -> Dict[str, Any]:
        """The observation of the current state (see the module docstring)."""
        if not self._obs:
            raise RuntimeError("observation() before reset()")
        out: Dict[str, Any] = dict(
            rgb=np.ascontiguousarray(np.asarray(self._obs[f"{self.camera}_image"], dtype=np.uint8)[::-1]),
            depth=np.ascontiguousarray(self._depth_metres(self._obs[f"{self.camera}_depth"])),
            ee_pose=self.ee_pose(),
            gripper=self.gripper_state(),
            joints=self.joint_positions(),
            step=self.step_count,
            success=self.success(),
            instruction=self.instruction,
        )
        if self.segmentation_enabled:
            seg = np.asarray(self._obs[f"{self.camera}_segmentation_element"]).reshape(self.height, self.width)
            out["segmentation"] = np.ascontiguousarray(seg[::-1].astype(np.int32))
        return out

    def third_person_rgb(self, camera: str = "agentview") -> np.ndarray:
        """An upright RGB render of ``camera`` (LIBERO's front view by default), ``third_person_size``^2."""
        s = self.third_person_size
        img = self._sim.render(camera_name=camera, width=s, height=s, depth=False)
        return np.ascontiguousarray(np.asarray(img, dtype=np.uint8)[::-1])

    # -- objects (privileged: for experts, tests and metrics) ------------------------------------

    def object_names(self) -> List[str]:
        """The task's movable objects (LIBERO's ``obj_body_id`` names, e.g. ``alphabet_soup_1``)."""
        return list(self._robo.obj_body_id)

    def _body(self, name: str) -> int:
        ids = self._robo.obj_body_id
        if name not in ids:
            raise KeyError(f"no object {name!r}; objects: {sorted(ids)}")
        return int(ids[name])

    def object_pose(self, name: str) -> np.ndarray:
        """Pose of object ``name``'s body in the base frame, 4x4."""
        sim = self._sim
        b = self._body(name)
        return self._world_to_base(_pose(sim.data.body_xpos[b], sim.data.body_xmat[b]))

    def object_geoms(self, name: str) -> np.ndarray:
        """Geom ids of object ``name`` (every geom of its body subtree)."""
        model = self._sim.model
        root = self._body(name)
        parent = np.asarray(model.body_parentid)
        out = []
        for g, b in enumerate(np.asarray(model.geom_bodyid)):
            b = int(b)
            while b not in (0, root):
                b = int(parent[b])
            if b == root:
                out.append(g)
        return np.asarray(out, dtype=np.int64)

    def object_bounds(self, name: str) -> Tuple[np.ndarray, np.ndarray]:
        """Axis-aligned bounds (low, high) of object ``name``'s geoms in the base frame, metres."""
        sim = self._sim
        inv = rigid_inverse(self.base_pose)
        corners = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], dtype=np.float64)
        pts = []
        for g in self.object_geoms(name):
            aabb = np.asarray(sim.model.geom_aabb[g], dtype=np.float64)
            local = corners * aabb[3:] + aabb[:3]
            R = np.asarray(sim.data.geom_xmat[g]).reshape(3, 3)
            world = local @ R.T + np.asarray(sim.data.geom_xpos[g])
            pts.append(world @ inv[:3, :3].T + inv[:3, 3])
        allp = np.concatenate(pts)
        return allp.min(0), allp.max(0)

    def object_mask(self, name: str, segmentation: np.ndarray) -> np.ndarray:
        """Pixels of ``segmentation`` (an observation's) that see object ``name``, bool ``[H, W]``."""
        return np.isin(np.asarray(segmentation), self.object_geoms(name))

    def close(self) -> None:
        """Free the simulator and its renderer."""
        self._env.close()

    def __enter__(self) -> "LiberoEnv":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
