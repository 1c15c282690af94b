"""Tabletop tasks for :class:`~atlasvla_client.envs.pybullet.env.PandaTabletopEnv`.

Every task lays out a seeded random scene in which what the arm needs leaves the wrist view (or
must be remembered), has an instruction string, a step limit and a success test computed ONLY from
simulator state:

* ``pick-place``: one coloured cube on one side of the robot, the tray on the other side, >= 0.40 m
  apart. The start view sees both; once the arm is over the cube the tray is out of the wrist view.
  Success: the cube rests inside the tray and the robot no longer touches it.
* ``pick-place-order``: two differently coloured cubes on one side, the tray on the other; the
  instruction names the order ("put the red cube in the tray, then the blue cube"). Success: both
  cubes rest in the tray, released, and they ENTERED the tray in the instructed order.
* ``return-to-start``: the arm starts at a random pose; a cube lies off to one side. "pick up the
  yellow cube and bring it back to where you started". Success: the cube is held off the table by
  both fingers and the end effector is within 3 cm of its start position. The start pose is never
  marked in the scene: the policy has to remember it.
"""

from __future__ import annotations

import math
from typing import Dict, List, Type

import numpy as np

from .env import DOWN, TABLE_Z, PandaTabletopEnv
from .geometry import rot_z

__all__ = ["Task", "PickPlace", "PickPlaceOrder", "ReturnToStart", "TASKS", "make_task", "task_names"]

COLORS = {
    "red": (0.85, 0.1, 0.1, 1.0),
    "blue": (0.1, 0.25, 0.9, 1.0),
    "yellow": (0.95, 0.85, 0.1, 1.0),
}
TRAY_COLOR = (0.2, 0.6, 0.25, 1.0)
TRAY_INNER_HALF = 0.11  # half extent of the tray floor that counts as "inside" (scale 0.5)
TRAY_ENTRY_Z = TABLE_Z + 0.09  # cube centre below this while over the floor = it entered the tray
TRAY_REST_Z = TABLE_Z + 0.06  # cube centre below this = resting in the tray


def inside_tray(cube_position, tray_position, z_max: float = TRAY_REST_Z) -> bool:
    """A cube centre (base frame, m) over the tray's floor and below ``z_max``."""
    c, t = np.asarray(cube_position), np.asarray(tray_position)
    return bool(np.all(np.abs(c[:2] - t[:2]) < TRAY_INNER_HALF) and c[2] < z_max)


class Task:
    """Base class. Subclasses set ``name``, ``max_steps`` and implement ``_layout``/``success``."""

    name = "task"
    max_steps = 150

    def __init__(self):
        self.instruction = ""
        self.info: dict = {}

    # called by env.reset(): place objects (env.add_cube / env.add_tray) and the arm, set instruction
    def reset(self, env: PandaTabletopEnv, rng: np.random.Generator) -> None:
        self.info = {}
        self._layout(env, rng)

    def _layout(self, env: PandaTabletopEnv, rng: np.random.Generator) -> None:
        raise NotImplementedError

    def update(self, env: PandaTabletopEnv) -> None:
        """Called after every control step (bookkeeping such as the order of tray entries)."""

    def success(self, env: PandaTabletopEnv) -> bool:
        raise NotImplementedError

    def failed(self, env: PandaTabletopEnv) -> bool:
        """True once success has become impossible (episode may stop early). Default: never."""
        return False

    def state(self) -> dict:
        """Privileged task bookkeeping (copied into obs['state']['task'])."""
        return dict(name=self.name, instruction=self.instruction, **self.info)

    # shared helpers ------------------------------------------------------------------------
    @staticmethod
    def _start_arm(
        env: PandaTabletopEnv, rng, center=(0.42, 0.0, 0.45), jitter=(0.03, 0.03, 0.03), yaw_jitter=0.15
    ) -> np.ndarray:
        pos = np.asarray(center) + rng.uniform(-1, 1, 3) * np.asarray(jitter)
        pos[2] += TABLE_Z
        env.teleport_ee(pos, rot_z(rng.uniform(-yaw_jitter, yaw_jitter)) @ DOWN)
        return env.ee_pose()[:3, 3].copy()

    @staticmethod
    def in_tray(env: PandaTabletopEnv, cube: str, tray: str = "tray", z_max: float = TRAY_REST_Z) -> bool:
        return inside_tray(env.object_position(cube), env.object_position(tray), z_max)

    @staticmethod
    def resting_in_tray(env: PandaTabletopEnv, cube: str, tray: str = "tray") -> bool:
        return Task.in_tray(env, cube, tray) and not env.touching_robot(cube)


def _sample_side_layout(rng, n_cubes: int):
    """Cubes on one side (y sign = side), tray on the other; everything >= 0.40 m from the cubes."""
    side = float(rng.choice([-1.0, 1.0]))
    for _ in range(1000):
        tray = np.array([rng.uniform(0.45, 0.58), -side * rng.uniform(0.24, 0.30)])
        cubes = []
        for _ in range(n_cubes):
            cubes.append(np.array([rng.uniform(0.40, 0.62), side * rng.uniform(0.10, 0.26)]))
        ok = all(np.linalg.norm(c - tray) >= 0.40 for c in cubes)
        ok &= all(np.linalg.norm(a - b) >= 0.10 for i, a in enumerate(cubes) for b in cubes[i + 1 :])
        if ok:
            return side, tray, cubes
    raise RuntimeError("could not sample a layout")


class PickPlace(Task):
    name = "pick-place"
    max_steps = 150

    def _layout(self, env, rng):
        _, tray_xy, (cube_xy,) = _sample_side_layout(rng, 1)
        color = str(rng.choice(sorted(COLORS)))
        env.add_tray("tray", tray_xy, color=TRAY_COLOR)
        env.add_cube("cube", cube_xy, yaw=rng.uniform(-math.pi / 4, math.pi / 4), color=COLORS[color])
        self.instruction = f"put the {color} cube in the tray"
        self.info = dict(cube_color=color, targets=["cube"], container="tray")
        self._start_arm(env, rng)

    def success(self, env):
        return self.resting_in_tray(env, "cube")


class PickPlaceOrder(Task):
    name = "pick-place-order"
    max_steps = 260

    def _layout(self, env, rng):
        _, tray_xy, cubes = _sample_side_layout(rng, 2)
        colors = [str(c) for c in rng.choice(sorted(COLORS), size=2, replace=False)]
        env.add_tray("tray", tray_xy, color=TRAY_COLOR)
        for color, xy in zip(colors, cubes):
            env.add_cube(f"{color}_cube", xy, yaw=rng.uniform(-math.pi / 4, math.pi / 4), color=COLORS[color])
        order = [colors[i] for i in rng.permutation(2)]
        self.instruction = f"put the {order[0]} cube in the tray, then the {order[1]} cube"
        self.info = dict(
            order=[f"{c}_cube" for c in order], targets=[f"{c}_cube" for c in order], container="tray", entered=[]
        )
        self._start_arm(env, rng)

    def update(self, env):
        entered: List[str] = self.info["entered"]
        for cube in self.info["order"]:
            if cube not in entered and self.in_tray(env, cube, z_max=TRAY_ENTRY_Z):
                entered.append(cube)

    def success(self, env):
        return self.info["entered"] == self.info["order"] and all(
            self.resting_in_tray(env, c) for c in self.info["order"]
        )

    def failed(self, env):
        entered = self.info["entered"]
        return len(entered) > 0 and entered != self.info["order"][: len(entered)]

    def state(self):
        s = super().state()
        s["entered"] = list(self.info["entered"])
        return s


class ReturnToStart(Task):
    name = "return-to-start"
    max_steps = 150
    tolerance = 0.03

    def _layout(self, env, rng):
        side = float(rng.choice([-1.0, 1.0]))
        cube_xy = np.array([rng.uniform(0.42, 0.60), side * rng.uniform(0.10, 0.22)])
        color = str(rng.choice(sorted(COLORS)))
        env.add_cube("cube", cube_xy, yaw=rng.uniform(-math.pi / 4, math.pi / 4), color=COLORS[color])
        # a random start on the far side of the cube, high enough that the cube is in the first view
        start = self._start_arm(env, rng, center=(0.44, -side * 0.03, 0.42), jitter=(0.04, 0.04, 0.04))
        self.instruction = f"pick up the {color} cube and bring it back to where you started"
        # lifted: the cube was held off the table at some step; closest_held_m: the end effector's
        # closest distance to the start while holding it (None until lifted). Bookkeeping for the
        # evaluation (a failure that never lifted vs one that lifted and went to the wrong place).
        self.info = dict(cube_color=color, targets=["cube"], start_position=start, lifted=False, closest_held_m=None)

    @staticmethod
    def _held(env) -> bool:
        return bool(env.touching_fingers("cube") == 2 and env.object_position("cube")[2] > TABLE_Z + 0.06)

    def _distance_to_start(self, env) -> float:
        return float(np.linalg.norm(env.ee_pose()[:3, 3] - self.info["start_position"]))

    def update(self, env):
        if self._held(env):
            d = self._distance_to_start(env)
            best = self.info["closest_held_m"]
            self.info["lifted"] = True
            self.info["closest_held_m"] = d if best is None else min(best, d)

    def success(self, env):
        return bool(self._held(env) and self._distance_to_start(env) < self.tolerance)

    def state(self):
        s = super().state()
        s["start_position"] = np.array(self.info["start_position"])
        return s


TASKS: Dict[str, Type[Task]] = {t.name: t for t in (PickPlace, PickPlaceOrder, ReturnToStart)}


def task_names() -> List[str]:
    return sorted(TASKS)


def make_task(name: str) -> Task:
    try:
        return TASKS[name]()
    except KeyError:
        raise ValueError(f"unknown task {name!r}; known: {', '.join(task_names())}") from None
