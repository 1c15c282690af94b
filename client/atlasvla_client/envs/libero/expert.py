"""Scripted pick-and-place expert for LIBERO, and ``collect``: its demonstrations in the project's dataset schema.

The expert reads privileged state from the simulator (object and container poses, collision-geom boxes) and
emits DELTA_EE actions ``[dx, dy, dz, drx, dry, drz, gripper]`` (metres / rotation vector in the robot base
frame, gripper 0 open / 1 close) that :class:`~atlasvla_client.envs.libero.env.LiberoEnv` maps onto LIBERO's
OSC_POSE controller (:mod:`.actions`). Every action lies inside the mapping's per-step limits, so the recorded
action is the executed one.

Tasks: a goal of the form ``(In OBJ CONTAINER_contain_region)`` (LIBERO-Object: "pick up the X and place it in
the basket") or ``(On OBJ PLATE)`` (LIBERO-Spatial: "... black bowl ... on the plate"), read from the task's
BDDL goal. Phases: above -> descend -> close -> lift -> transport -> lower -> release -> retreat. The grasp is a
top grasp across the object's narrower horizontal side (boxes) or along the current closing axis (round
objects), with the yaw and the offset along the long side chosen to keep the open hand and fingers clear of the
neighbours; bowls are pinched at the rim on the side with more room.

Layouts: each episode resets the task with its own placement sampler (the one LIBERO's ``env.reset()`` uses)
from a layout seed, never from the official evaluation initial states; a layout whose objects all lie within
:data:`MIN_LAYOUT_DISTANCE` of one of the task's 50 official initial states is rejected and the next seed is
drawn (``seed + k * SEED_STRIDE``). Episodes are kept whatever the outcome (``success`` attribute).

CLI (``python -m atlasvla_client.envs.libero collect``)::

    collect --suite libero_object --tasks 0-9 --per-task 50 --out DIR [--image-size 128] [--workers N]
            [--resume] [--seed BASE]

Episode ``k`` of task ``t`` is ``DIR/episode_{t * 1000 + k:06d}.h5`` with layout seed ``BASE + t * 1000 + k``.
``--resume`` skips episodes whose file is complete (and removes the temporary files of an interrupted run);
without it an existing complete file is an error. ``DIR/index.json`` is rebuilt at the end. A JSON line per
episode goes to stdout.
"""

from __future__ import annotations

import argparse
import json
import math
import multiprocessing
import os
import sys
import time
from dataclasses import dataclass, field
from typing import Any, Dict, Iterator, List, Optional, Sequence, Tuple

import numpy as np

from ..demonstrations import episode_path, is_complete, remove_stale_temporaries, write_episode, write_index
from .run import MAX_STEPS, parse_range

__all__ = [
    "EPISODES_PER_TASK_STRIDE",
    "MIN_LAYOUT_DISTANCE",
    "PickPlaceExpert",
    "TaskSpec",
    "add_arguments",
    "collect",
    "layout_distance",
    "record_episode",
    "reset_to_new_layout",
    "run",
    "so3_log",
    "task_spec",
]

#: No-op steps after a reset for the objects to come to rest (as LIBERO's evaluation).
SETTLE_STEPS = 10
#: A layout counts as new only if, for every official initial state, some object lies this far (m, xy) from it.
#: LIBERO's samplers place most objects within +-5 mm (the basket +-15 mm) of fixed spots, so new layouts are
#: other draws from the distribution the official states were drawn from: millimetres, not centimetres, apart.
MIN_LAYOUT_DISTANCE = 0.001
#: Episode files and layout seeds of task t start at t * EPISODES_PER_TASK_STRIDE.
EPISODES_PER_TASK_STRIDE = 1000
#: Seed increment for a layout that is rejected (too close to an official initial state).
SEED_STRIDE = 1_000_003
DEFAULT_SEED = 100_000

#: Share of the remaining position / rotation error commanded per step.
POSITION_GAIN = 0.53
ROTATION_GAIN = 0.3
#: Lowest finger collision point below the grip site, metres.
FINGER_BELOW_SITE = 0.0131
OPEN, CLOSE = 0.0, 1.0
GRIPPER_STEPS = 12


# -- small rotation helpers (numpy only) --------------------------------------------------------------------------


def so3_log(R: np.ndarray) -> np.ndarray:
    """Rotation vector (axis * angle, radians) of a rotation matrix."""
    R = np.asarray(R, dtype=np.float64).reshape(3, 3)
    cos = float(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0))
    angle = math.acos(cos)
    v = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    if angle < 1e-6:
        return 0.5 * v
    if math.pi - angle < 1e-4:
        # near pi: axis from the diagonal of (R + I) / 2 = a a^T
        M = (R + np.eye(3)) / 2.0
        i = int(np.argmax(np.diag(M)))
        axis = M[:, i] / math.sqrt(max(M[i, i], 1e-12))
        if v @ axis < 0:
            axis = -axis
        return axis * angle
    return v * (angle / (2.0 * math.sin(angle)))


def _down_rotation(closing_axis: np.ndarray) -> np.ndarray:
    """Grip-site orientation pointing straight down with its closing axis (site x) along ``closing_axis``."""
    x = np.array([closing_axis[0], closing_axis[1], 0.0])
    x /= np.linalg.norm(x)
    z = np.array([0.0, 0.0, -1.0])
    return np.stack([x, np.cross(z, x), z], 1)


# -- privileged scene access -------------------------------------------------------------------------------------


@dataclass
class _Box:
    lo: np.ndarray  # world AABB of the collision geoms
    hi: np.ndarray
    R: np.ndarray  # body orientation (world)
    pos: np.ndarray  # body origin (world)
    local_extent: np.ndarray  # extent of the collision geoms along the body axes

    @property
    def centre(self) -> np.ndarray:
        return (self.lo + self.hi) / 2.0


class _Scene:
    """World-frame reads of a LiberoEnv's simulator. The env rebuilds its simulator on every reset: make a
    new scene after each reset."""

    def __init__(self, env: Any) -> None:
        self.env = env
        robo = env.robosuite_env
        self.robo = robo
        self.m = robo.sim.model._model
        self.d = robo.sim.data._data
        self.site = robo.sim.model.site_name2id(robo.robots[0].controller.eef_name)
        self._bodies: Dict[str, List[int]] = {}

    def eef(self) -> Tuple[np.ndarray, np.ndarray]:
        return self.d.site_xpos[self.site].copy(), self.d.site_xmat[self.site].reshape(3, 3).copy()

    def objects(self) -> List[str]:
        return list(self.robo.objects_dict)

    def _subtree(self, name: str) -> List[int]:
        if name not in self._bodies:
            root = int(self.robo.obj_body_id[name])
            out = []
            for b in range(self.m.nbody):
                x = b
                while x not in (0, root):
                    x = int(self.m.body_parentid[x])
                if x == root:
                    out.append(b)
            self._bodies[name] = out
        return self._bodies[name]

    def box(self, name: str) -> _Box:
        root = int(self.robo.obj_body_id[name])
        bodies = set(self._subtree(name))
        Rb, pb = self.d.xmat[root].reshape(3, 3).copy(), self.d.xpos[root].copy()
        wlo, whi = np.full(3, np.inf), np.full(3, -np.inf)
        llo, lhi = np.full(3, np.inf), np.full(3, -np.inf)
        corners = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], dtype=np.float64)
        for g in range(self.m.ngeom):
            if int(self.m.geom_bodyid[g]) not in bodies:
                continue
            if self.m.geom_contype[g] == 0 and self.m.geom_conaffinity[g] == 0:
                continue  # visual only
            c, h = self.m.geom_aabb[g][:3], self.m.geom_aabb[g][3:]
            R, p = self.d.geom_xmat[g].reshape(3, 3), self.d.geom_xpos[g]
            w = (corners * h + c) @ R.T + p
            loc = (w - pb) @ Rb
            wlo, whi = np.minimum(wlo, w.min(0)), np.maximum(whi, w.max(0))
            llo, lhi = np.minimum(llo, loc.min(0)), np.maximum(lhi, loc.max(0))
        return _Box(lo=wlo, hi=whi, R=Rb, pos=pb, local_extent=lhi - llo)

    def site_pos(self, name: str) -> np.ndarray:
        return self.d.site_xpos[self.robo.sim.model.site_name2id(name)].copy()


# -- task ------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class TaskSpec:
    """What to move where: ``mode`` "container" (into ``place``'s contain region) or "plate" (on top of it)."""

    obj: str
    place: str
    mode: str


def task_spec(env: Any) -> TaskSpec:
    """The pick-and-place goal of a LiberoEnv's task, from its BDDL goal; ``ValueError`` for other goals."""
    goal = env.robosuite_env.parsed_problem["goal_state"]
    if len(goal) == 1 and len(goal[0]) == 3:
        pred, obj, target = (str(x).lower() for x in goal[0])
        if pred == "in" and target.endswith("_contain_region"):
            return TaskSpec(obj=obj, place=target[: -len("_contain_region")], mode="container")
        if pred == "on" and target in env.robosuite_env.obj_body_id:
            return TaskSpec(obj=obj, place=target, mode="plate")
    raise ValueError(f"task {env.task_name!r}: the scripted expert handles one In/On pick-and-place goal, not {goal}")


# -- the expert ------------------------------------------------------------------------------------------------


class PickPlaceExpert:
    """Privileged pick-and-place controller for one episode (build it after the env's reset and settling).

    ``act()`` returns the next DELTA_EE action (float32 ``[7]``, base frame) from the simulator state;
    ``phase`` names the current phase."""

    def __init__(self, env: Any, spec: TaskSpec) -> None:
        self.env = env
        self.scene = _Scene(env)
        self.spec = spec
        mapping = env.action_mapping
        self.max_t = np.asarray(mapping.max_translation, dtype=np.float64)
        self.max_r = np.asarray(mapping.max_rotation, dtype=np.float64)
        self.R_bw = np.asarray(env.base_pose, dtype=np.float64)[:3, :3].T
        self.phase, self.k = "above", 0
        self.hold: Optional[np.ndarray] = None  # object bottom-centre relative to the grip site, after the grasp
        self._g_close: Optional[np.ndarray] = None
        self.clutter_penalty = 0.0
        if spec.mode == "container":
            self._plan_top_grasp()
        else:
            self._plan_rim_grasp()

    # planning

    def _plan_top_grasp(self) -> None:
        ob = self.scene.box(self.spec.obj)
        _, R0 = self.scene.eef()
        cur = R0[:, 0]
        axes = [i for i in range(3) if abs(ob.R[2, i]) < 0.7]  # body axes that lie roughly horizontal
        boxy = len(axes) == 2 and abs(ob.local_extent[axes[0]] - ob.local_extent[axes[1]]) > 0.008
        if boxy:
            i = min(axes, key=lambda j: ob.local_extent[j])
            j = max(axes, key=lambda j: ob.local_extent[j])
            n = ob.R[:, i].copy()
            n[2] = 0.0
            n /= np.linalg.norm(n)
            if n @ cur < 0:
                n = -n
            narrow, longw = float(ob.local_extent[i]), float(ob.local_extent[j])
        else:
            n = cur.copy() if np.linalg.norm(cur[:2]) > 1e-6 else np.array([0.0, 1.0, 0.0])
            n[2] = 0.0
            n /= np.linalg.norm(n)
            narrow, longw = float(ob.hi[0] - ob.lo[0]), 0.0
        long_dir = np.array([-n[1], n[0]])
        h = float(ob.hi[2] - ob.lo[2])
        zg = max(ob.hi[2] - 0.03, ob.lo[2] + 0.5 * h, ob.lo[2] + FINGER_BELOW_SITE + 0.004)
        offsets = [0.0, -0.01, 0.01, -0.02, 0.02] if boxy and longw > 0.06 else [0.0]
        best: Optional[Tuple[float, np.ndarray, np.ndarray, float]] = None
        for yaw in (0, 10, -10, 20, -20, 35, -35, 50, -50, 70, -70, 90):
            th = math.radians(yaw)
            if boxy and narrow * math.cos(th) + longw * abs(math.sin(th)) > 0.07:
                continue  # wider than the open fingers
            c, s = math.cos(th), math.sin(th)
            nn = np.array([c * n[0] - s * n[1], s * n[0] + c * n[1], 0.0])
            for off in offsets:
                xy = ob.centre[:2] + off * long_dir
                pen = self._footprint_penalty(xy, nn[:2], zg)
                cost = pen * 100 + abs(off) + 0.001 * abs(yaw)
                if best is None or cost < best[0]:
                    best = (cost, nn, off * long_dir, pen)
        if best is None:  # every yaw too wide: grasp across the narrow side anyway
            best = (0.0, np.array([n[0], n[1], 0.0]), np.zeros(2), 0.0)
        self.R_goal = _down_rotation(best[1])
        self.xy_off = best[2]
        self.clutter_penalty = float(best[3])
        self.grasp_off = np.array([0.0, 0.0, zg - ob.lo[2]])  # relative to the object's bottom centre

    def _plan_rim_grasp(self) -> None:
        ob = self.scene.box(self.spec.obj)
        self.R_goal = _down_rotation(np.array([0.0, 1.0, 0.0]))
        r = 0.5 * min(ob.hi[0] - ob.lo[0], ob.hi[1] - ob.lo[1]) - 0.012
        best, side = -1.0, 1.0
        for s in (1.0, -1.0):
            p = ob.centre[:2] + np.array([0.0, s * r])
            others = [o for o in self.scene.objects() if o not in (self.spec.obj, self.spec.place)]
            clear = min([float(np.linalg.norm(p - self.scene.box(o).centre[:2])) for o in others] + [1.0])
            if clear > best:
                best, side = clear, s
        self.xy_off = np.array([0.0, side * r])
        self.grasp_off = np.array([0.0, 0.0, (ob.hi[2] - ob.lo[2]) - 0.018])

    def _footprint_penalty(self, xy: np.ndarray, close_axis: np.ndarray, zg: float) -> float:
        """Overlap (m^2) of the open hand (+-0.115 m along the closing axis, +-0.042 m across, from 2.6 cm above
        the grip site) and the fingers (+-0.06 m, +-0.02 m, from 1.2 cm below) with the neighbours' boxes."""
        a = close_axis / np.linalg.norm(close_axis)
        b = np.array([-a[1], a[0]])
        pen = 0.0
        for o in self.scene.objects():
            if o == self.spec.obj:
                continue
            ob = self.scene.box(o)
            for hx, hy, zbot in ((0.115, 0.042, zg + 0.026), (0.06, 0.02, zg - 0.012)):
                if ob.hi[2] <= zbot:
                    continue
                u, w = np.meshgrid(np.linspace(-hx, hx, 15), np.linspace(-hy, hy, 5))
                pts = xy + u.reshape(-1, 1) * a + w.reshape(-1, 1) * b
                inside = np.all((pts > ob.lo[:2] - 0.01) & (pts < ob.hi[:2] + 0.01), 1)
                pen += float(inside.mean()) * 4 * hx * hy
        return pen

    # control

    def _servo(self, p_goal: np.ndarray, grip: float, gain: float = POSITION_GAIN) -> Tuple[np.ndarray, float, float]:
        p, R = self.scene.eef()
        dp = np.clip(gain * (p_goal - p), -self.max_t, self.max_t)
        w = so3_log(self.R_goal @ R.T)  # world-frame rotation error
        dr = np.clip(ROTATION_GAIN * w, -self.max_r, self.max_r)
        action = np.concatenate([self.R_bw @ dp, self.R_bw @ dr, [grip]]).astype(np.float32)
        return action, float(np.linalg.norm(p_goal - p)), float(np.linalg.norm(w))

    def _grasp_point(self) -> Tuple[np.ndarray, _Box]:
        ob = self.scene.box(self.spec.obj)
        base = np.r_[ob.centre[:2] + self.xy_off, ob.lo[2]]
        return base + self.grasp_off, ob

    def _place(self) -> Tuple[np.ndarray, float, float]:
        pb = self.scene.box(self.spec.place)
        if self.spec.mode == "container":
            xy = self.scene.site_pos(self.spec.place + "_contain_region")[:2]
            return xy, float(pb.hi[2] - 0.06), float(pb.hi[2])  # object bottom 6 cm below the rim
        return pb.pos[:2].copy(), float(pb.hi[2] + 0.012), float(pb.hi[2])  # On(): body origins within 3 cm

    def _next(self, phase: str) -> None:
        self.phase, self.k = phase, 0

    def act(self) -> np.ndarray:
        """The DELTA_EE action for the current simulator state (advances the phase machine)."""
        ph = self.phase
        self.k += 1
        p, _ = self.scene.eef()
        if ph == "above":
            g, ob = self._grasp_point()
            a, ep, er = self._servo(np.r_[g[:2], max(ob.hi[2] + 0.06, g[2] + 0.06)], OPEN)
            if (ep < 0.01 and er < 0.05) or self.k > 60:
                self._next("descend")
            return a
        if ph == "descend":
            g, _ = self._grasp_point()
            a, ep, _ = self._servo(g, OPEN)
            if ep < 0.006 or self.k > 40:
                self._next("close")
            return a
        if ph == "close":
            if self.k == 1 or self._g_close is None:
                self._g_close, _ = self._grasp_point()
            a, _, _ = self._servo(self._g_close, CLOSE)
            if self.k >= GRIPPER_STEPS:
                ob = self.scene.box(self.spec.obj)
                ref = ob.centre[:2] if self.spec.mode == "container" else ob.pos[:2]
                self.hold = np.r_[ref - p[:2], ob.lo[2] - p[2]]
                self._next("lift")
            return a
        assert self.hold is not None
        xy, bottom_z, rim = self._place()
        carry_z = rim + 0.04 - self.hold[2]  # object bottom 4 cm above the rim / plate
        target_xy = xy - self.hold[:2]
        if ph == "lift":
            a, _, _ = self._servo(np.r_[p[:2], carry_z], CLOSE)
            if abs(p[2] - carry_z) < 0.01 or self.k > 40:
                self._next("transport")
            return a
        if ph == "transport":
            a, _, _ = self._servo(np.r_[target_xy, carry_z], CLOSE)
            if np.linalg.norm(p[:2] - target_xy) < 0.01 or self.k > 80:
                self._next("lower")
            return a
        if ph == "lower":
            a, ep, _ = self._servo(np.r_[target_xy, bottom_z - self.hold[2]], CLOSE)
            if ep < 0.008 or self.k > 40:
                self._next("release")
            return a
        if ph == "release":
            a, _, _ = self._servo(p, OPEN, gain=0.0)
            if self.k >= GRIPPER_STEPS:
                self._next("retreat")
            return a
        a, _, _ = self._servo(np.r_[p[:2], carry_z + 0.05], OPEN)  # retreat, then hold there
        return a


# -- layouts ---------------------------------------------------------------------------------------------------


def _object_xy(env: Any, states: np.ndarray) -> np.ndarray:
    """xy of every movable object's free joint in flat MuJoCo states ``[N, D]`` -> ``[N, objects, 2]``."""
    sim = env.sim
    adrs = []
    for obj in env.robosuite_env.objects_dict.values():
        start, _ = sim.model.get_joint_qpos_addr(obj.joints[-1])
        adrs.append(int(start))
    qpos = np.asarray(states, dtype=np.float64).reshape(len(states), -1)[:, 1 : 1 + sim.model.nq]
    return np.stack([qpos[:, [a, a + 1]] for a in adrs], 1)


def layout_distance(env: Any, state: np.ndarray) -> float:
    """How far a layout is from the task's official initial states: min over those states of the largest xy
    distance (m) of an object between the two."""
    official = _object_xy(env, env.init_states())
    mine = _object_xy(env, np.asarray(state)[None])[0]
    return float(np.min(np.max(np.linalg.norm(official - mine[None], axis=2), axis=1)))


def reset_to_new_layout(env: Any, seed: int, max_tries: int = 20) -> Tuple[Dict[str, Any], int, float]:
    """Reset ``env`` to a layout drawn by the task's own placement sampler from ``seed`` (LIBERO's samplers
    draw from numpy's global generator, which ``seed`` seeds); a layout within :data:`MIN_LAYOUT_DISTANCE` of
    an official initial state is replaced by the one of ``seed + SEED_STRIDE`` (and so on).

    Returns ``(observation, seed used, distance to the nearest official initial state)``."""
    for k in range(max_tries):
        s = int(seed) + k * SEED_STRIDE
        env.reset_sampled_layout(s)
        state = env.get_state()
        dist = layout_distance(env, state)
        if dist >= MIN_LAYOUT_DISTANCE:
            return env.set_state(state), s, dist
    raise RuntimeError(f"{max_tries} layouts from seed {seed} all repeat official initial states")


# -- recording -------------------------------------------------------------------------------------------------


@dataclass
class EpisodeRecord:
    """One recorded episode: per-step arrays (row t = observation at t and the action taken from it)."""

    rgb: List[np.ndarray] = field(default_factory=list)
    depth: List[np.ndarray] = field(default_factory=list)
    ee_pose: List[np.ndarray] = field(default_factory=list)
    gripper: List[float] = field(default_factory=list)
    joints: List[np.ndarray] = field(default_factory=list)
    actions: List[np.ndarray] = field(default_factory=list)
    states: List[np.ndarray] = field(default_factory=list)
    success: bool = False
    phases: List[Tuple[str, int]] = field(default_factory=list)

    def add(self, obs: Dict[str, Any], action: np.ndarray, state: Optional[np.ndarray] = None) -> None:
        self.rgb.append(obs["rgb"])
        self.depth.append(obs["depth"])
        self.ee_pose.append(obs["ee_pose"])
        self.gripper.append(float(obs["gripper"]))
        self.joints.append(obs["joints"])
        self.actions.append(np.asarray(action, dtype=np.float32))
        if state is not None:
            self.states.append(state)

    def __len__(self) -> int:
        return len(self.actions)


def record_episode(
    env: Any, max_steps: int, obs: Dict[str, Any], keep_states: bool = False, spec: Optional[TaskSpec] = None
) -> EpisodeRecord:
    """Run the expert from the current (settled) state for at most ``max_steps`` steps, or until the task
    succeeds; the last recorded action is the one after which the task was done."""
    expert = PickPlaceExpert(env, spec or task_spec(env))
    rec = EpisodeRecord()
    for t in range(int(max_steps)):
        state = env.get_state() if keep_states else None
        action = expert.act()
        if not rec.phases or rec.phases[-1][0] != expert.phase:
            rec.phases.append((expert.phase, t))
        rec.add(obs, action, state)
        obs = env.step(action)
        if obs["success"]:
            rec.success = True
            break
    return rec


# -- collection ------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class _Job:
    suite: str
    task_id: int
    k: int
    index: int
    seed: int
    path: str
    image_size: int
    max_steps: int
    depth_format: str


_WORKER_ENV: Dict[str, Any] = {}


def _env_for(job: _Job) -> Any:
    from .env import LiberoEnv

    key = (job.suite, job.task_id, job.image_size)
    cached = _WORKER_ENV.get("env")
    if cached is not None and _WORKER_ENV.get("key") == key:
        return cached
    if cached is not None:
        cached.close()
    env = LiberoEnv(job.suite, job.task_id, image_size=job.image_size)
    _WORKER_ENV.update(env=env, key=key)
    return env


def _run_job(job: _Job) -> Dict[str, Any]:
    t0 = time.perf_counter()
    env = _env_for(job)
    spec = task_spec(env)
    _, seed_used, dist = reset_to_new_layout(env, job.seed)
    obs = env.settle(SETTLE_STEPS)
    t_reset = time.perf_counter() - t0
    rec = record_episode(env, job.max_steps, obs, spec=spec)
    t_ep = time.perf_counter() - t0 - t_reset
    meta = dict(
        suite=job.suite,
        task_id=job.task_id,
        task_name=env.task_name,
        episode_in_task=job.k,
        layout_seed=seed_used,
        layout_distance_to_official_m=round(dist, 4),
        settle_steps=SETTLE_STEPS,
        max_steps=job.max_steps,
        image_size=job.image_size,
        expert=dict(obj=spec.obj, place=spec.place, mode=spec.mode, phases=rec.phases),
        timing_s=dict(reset=round(t_reset, 2), episode=round(t_ep, 2)),
    )
    write_episode(
        job.path,
        wrist_rgb=np.stack(rec.rgb),
        depth=np.stack(rec.depth),
        ee_pose=np.stack(rec.ee_pose),
        gripper=np.asarray(rec.gripper, dtype=np.float32),
        joints=np.stack(rec.joints),
        actions=np.stack(rec.actions),
        intrinsics=env.intrinsics,
        hand_to_camera=env.hand_to_camera,
        instruction=env.instruction,
        task=f"{job.suite}/{env.task_name}",
        seed=seed_used,
        success=rec.success,
        control_dt=env.control_dt,
        source="scripted-expert",
        metadata=meta,
        depth_format=job.depth_format,
    )
    return dict(
        file=os.path.basename(job.path),
        suite=job.suite,
        task=job.task_id,
        episode=job.k,
        seed=seed_used,
        success=rec.success,
        steps=len(rec),
        reset_s=round(t_reset, 2),
        episode_s=round(t_ep, 2),
    )


def _jobs(args: argparse.Namespace) -> Iterator[_Job]:
    if args.per_task > EPISODES_PER_TASK_STRIDE:
        raise ValueError(f"--per-task is at most {EPISODES_PER_TASK_STRIDE}")
    max_steps = args.max_steps or MAX_STEPS.get(args.suite, 300)
    for t in parse_range(args.tasks):
        for k in range(args.per_task):
            index = t * EPISODES_PER_TASK_STRIDE + k
            yield _Job(
                suite=args.suite,
                task_id=t,
                k=k,
                index=index,
                seed=int(args.seed) + index,
                path=episode_path(args.out, index),
                image_size=int(args.image_size),
                max_steps=int(max_steps),
                depth_format=args.depth_format,
            )


def collect(args: argparse.Namespace) -> Dict[str, Any]:
    """Run the collection described by ``args`` (see :func:`add_arguments`); returns a summary."""
    os.makedirs(args.out, exist_ok=True)
    jobs = list(_jobs(args))
    done = [j for j in jobs if is_complete(j.path)]
    if done and not args.resume:
        raise FileExistsError(f"{len(done)} episodes already in {args.out} (e.g. {done[0].path}); use --resume")
    if args.resume:
        remove_stale_temporaries(args.out)
    todo = [j for j in jobs if not is_complete(j.path)]
    print(
        json.dumps(dict(event="start", episodes=len(jobs), already_complete=len(jobs) - len(todo), out=args.out)),
        flush=True,
    )
    results: List[Dict[str, Any]] = []
    t0 = time.perf_counter()
    workers = max(1, int(args.workers))

    def report(r: Dict[str, Any]) -> None:
        results.append(r)
        minutes = (time.perf_counter() - t0) / 60.0
        r = dict(r, done=len(results), todo=len(todo), episodes_per_min=round(len(results) / max(minutes, 1e-9), 2))
        print(json.dumps(r), flush=True)

    if workers == 1:
        for job in todo:
            report(_run_job(job))
    else:
        ctx = multiprocessing.get_context("spawn")
        with ctx.Pool(workers, maxtasksperchild=None) as pool:
            for r in pool.imap_unordered(_run_job, todo, chunksize=1):
                report(r)
    index = write_index(args.out)
    minutes = (time.perf_counter() - t0) / 60.0
    summary = dict(
        event="done",
        written=len(results),
        successful=int(sum(r["success"] for r in results)),
        minutes=round(minutes, 2),
        episodes_per_min=round(len(results) / max(minutes, 1e-9), 2),
        index_episodes=index["num_episodes"],
        index_successful=index["num_successful"],
    )
    print(json.dumps(summary), flush=True)
    return summary


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``collect``."""
    parser.add_argument("--suite", default="libero_object", help="libero_object (default) or libero_spatial")
    parser.add_argument("--tasks", default="0-9", help="task ids, e.g. 0-9 or 0,3,5 (default 0-9)")
    parser.add_argument("--per-task", type=int, default=50, help="episodes per task (default 50)")
    parser.add_argument("--out", required=True, help="output directory")
    parser.add_argument("--image-size", type=int, default=128, help="wrist image side in pixels (default 128)")
    parser.add_argument("--workers", type=int, default=1, help="parallel worker processes (default 1)")
    parser.add_argument("--resume", action="store_true", help="skip episodes already complete in --out")
    parser.add_argument(
        "--seed",
        type=int,
        default=DEFAULT_SEED,
        help=f"base layout seed: episode k of task t uses BASE + t * 1000 + k (default {DEFAULT_SEED})",
    )
    parser.add_argument("--max-steps", type=int, default=None, help="step limit (default: the suite's)")
    parser.add_argument(
        "--depth-format", choices=("uint16", "float32"), default="uint16", help="on-disk depth (default uint16 mm)"
    )


def run(args: argparse.Namespace) -> int:
    """``collect`` entry point; returns the exit code."""
    try:
        collect(args)
    except (FileExistsError, ValueError) as exc:
        print(f"collect: {exc}", file=sys.stderr)
        return 2
    return 0


def _main(argv: Optional[Sequence[str]] = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m atlasvla_client.envs.libero.expert")
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(_main())
