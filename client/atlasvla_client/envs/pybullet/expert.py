"""Scripted experts: privileged-state controllers that emit DELTA_EE actions.

``ScriptedExpert(seed).act(obs) -> np.float32[7]`` reads ``obs["state"]`` (object poses, task
bookkeeping) and ``obs["ee_pose"]``, and returns an action in exactly the format a policy emits:
``(dx, dy, dz, drx, dry, drz, gripper)``, base frame, rotation vector applied as
``R_next = Exp(dr) @ R``, gripper 0 = open / 1 = close. Actions never exceed the env's clip limits,
so the recorded action is the executed action.

Each episode draws its own speed, approach/carry/release heights and placement offsets from the
seed, and adds small Gaussian noise to every translation, so demonstrations differ. The expert
re-tries a grasp that missed and re-picks a cube that dropped.

``ScriptedExpert(seed, follow=True)`` labels states it does not drive (on-policy data, DAgger: Ross et
al., 2011): a policy moves the arm and the expert, called every step, says what it would do there.
Its plan is then re-synchronised with the state every step (a held target skips to the lift, a cube
already in the container completes its pick and place, a hand that is low beside the cube
re-aligns at its height (rising only to clear the cube) and descends from any height above the
approach, a place whose cube is still held after the release opens again), so a label never undoes
progress the policy made by another path. (Without the low re-alignment, the plain expert's
"back up to the approach height" made 95-98% of the on-policy labels near the table rise, where the
demonstrations' never do; with it 65-72%.)

:func:`expert_plan` gives the expert's own next K actions from a state (a copy of the expert drives a
lookahead of the env, which is then put back): the chunk a demonstration from that state would hold,
where K follow-mode labels along another controller's path string together actions from K different
states.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import List, Optional

import numpy as np

from .env import DOWN, TABLE_Z
from .geometry import quat_to_matrix, rot_z, so3_log
from .tasks import TRAY_ENTRY_Z, inside_tray

__all__ = ["ApproachPerturbation", "ScriptedExpert", "expert_plan", "run_expert_episode"]


def _yaw_of(R: np.ndarray) -> float:
    return math.atan2(R[1, 0], R[0, 0])


def _wrap_quarter(a: float) -> float:
    """Wrap an angle to [-pi/4, pi/4) (a cube looks the same every 90 degrees)."""
    return (a + math.pi / 4) % (math.pi / 2) - math.pi / 4


@dataclass
class _Sub:
    kind: str  # "pick" | "place" | "goto"
    target: str = ""  # object name (pick: the cube, place: the container)
    offset: Optional[np.ndarray] = None
    goal: Optional[np.ndarray] = None


class ScriptedExpert:
    """Task-generic pick / place / go-to expert driven by privileged state.

    Parameters are drawn per episode in :meth:`reset` from ``seed``; ``noise=False`` gives the
    deterministic nominal expert; ``follow=True`` re-synchronises the plan with the state every
    step, for labelling states another controller visits (module docstring). Off, the expert's own
    rollouts are exactly as before.
    """

    def __init__(
        self,
        seed: int = 0,
        noise: bool = True,
        max_translation: float = 0.05,
        max_rotation: float = 0.25,
        follow: bool = False,
    ):
        self.seed = int(seed)
        self.noise = bool(noise)
        self.follow = bool(follow)
        self.max_translation = float(max_translation)
        self.max_rotation = float(max_rotation)
        self.plan: List[_Sub] = []
        self.done = False

    # ------------------------------------------------------------------ episode
    def reset(self, obs: dict) -> None:
        rng = np.random.default_rng([self.seed, 7919])
        self.rng = rng
        n = self.noise
        self.v_fast = rng.uniform(0.032, 0.045) if n else 0.04  # m per control step
        self.v_slow = rng.uniform(0.018, 0.026) if n else 0.022
        self.sigma = 0.0025 if n else 0.0
        self.approach_h = TABLE_Z + (rng.uniform(0.09, 0.14) if n else 0.11)
        self.carry_h = TABLE_Z + (rng.uniform(0.17, 0.23) if n else 0.2)
        self.release_h = TABLE_Z + (rng.uniform(0.09, 0.11) if n else 0.1)
        self.grasp_dz = rng.uniform(-0.008, 0.0) if n else -0.004
        self.close_steps = int(rng.integers(3, 5)) if n else 3
        task = obs["state"]["task"]
        name = task.get("name", "")
        targets = list(task.get("targets", []))
        plan: List[_Sub] = []
        if name == "return-to-start":
            plan = [_Sub("pick", targets[0]), _Sub("goto", goal=np.asarray(task["start_position"]))]
        else:
            container = task.get("container", "tray")
            # spread several cubes over the tray floor
            slots = [np.array([-0.045, 0.0]), np.array([0.045, 0.0])] if len(targets) > 1 else [np.zeros(2)]
            for cube, slot in zip(targets, slots):
                jitter = rng.uniform(-0.02, 0.02, 2) if n else np.zeros(2)
                plan += [_Sub("pick", cube), _Sub("place", container, offset=slot + jitter)]
        self.plan = plan
        self.sub = 0
        self.phase = 0
        self.phase_steps = 0
        self.grasp_yaw = 0.0
        self.done = False

    # ------------------------------------------------------------------ control
    def act(self, obs: dict) -> np.ndarray:
        if not self.plan and not self.done:
            self.reset(obs)
        T = np.asarray(obs["ee_pose"], dtype=np.float64)
        pos, R = T[:3, 3], T[:3, :3]
        objs = obs["state"]["objects"]
        if self.follow and not self.done:
            self._resync(obs, objs)
        if self.done or self.sub >= len(self.plan):
            self.done = True
            return self._action(pos, R, pos, _yaw_of(R), grip=self._last_grip, fast=False)
        sub = self.plan[self.sub]
        self.phase_steps += 1
        if sub.kind == "pick":
            return self._pick(obs, sub, pos, R, objs)
        if sub.kind == "place":
            return self._place(obs, sub, pos, R, objs)
        return self._goto(obs, sub, pos, R)

    _last_grip = 0.0
    CLEAR_DZ = 0.045  # follow mode: hand height over the cube's centre that clears its top (5 cm cube) by 2 cm

    def _next_phase(self):
        self.phase += 1
        self.phase_steps = 0

    def _next_sub(self):
        self.sub += 1
        self.phase = 0
        self.phase_steps = 0

    # ------------------------------------------------------------------ follow mode
    def _container_of(self, i: int) -> str:
        """The container sub-task ``i`` (a pick or a place) delivers to ('' for none)."""
        sub = self.plan[i]
        if sub.kind == "place":
            return sub.target
        nxt = self.plan[i + 1] if i + 1 < len(self.plan) else None
        return nxt.target if nxt is not None and nxt.kind == "place" else ""

    def _cube_of(self, i: int) -> str:
        sub = self.plan[i]
        if sub.kind == "pick":
            return sub.target
        return self.plan[i - 1].target if i > 0 and self.plan[i - 1].kind == "pick" else ""

    @staticmethod
    def _in_container(objs: dict, cube: str, container: str) -> bool:
        """The cube is over the container's floor and low enough to have entered it (as the tasks judge)."""
        if container not in objs or cube not in objs:
            return False
        return inside_tray(objs[cube]["position"], objs[container]["position"], TRAY_ENTRY_Z)

    def _resync(self, obs: dict, objs: dict) -> None:
        """Follow mode: move the plan to where the state says the task is (see the module docstring)."""
        while self.sub < len(self.plan):
            sub, cube, box = self.plan[self.sub], self._cube_of(self.sub), self._container_of(self.sub)
            if (
                sub.kind in ("pick", "place")
                and cube
                and box
                and not self._holding(obs, cube)
                and self._in_container(objs, cube, box)
            ):
                self.sub += 2 if sub.kind == "pick" else 1  # delivered already: pick (+ place) done
                self.phase = 0
                self.phase_steps = 0
                continue
            break
        if self.sub >= len(self.plan):
            self.done = True
            return
        sub = self.plan[self.sub]
        if sub.kind == "pick" and self.phase < 3 and self._holding(obs, sub.target):
            self.phase = 3  # grasped by another path: lift
            self.phase_steps = 0
        elif sub.kind == "place" and self.phase == 3 and self._holding(obs, self._cube_of(self.sub)):
            self.phase = 2  # still held after the release: open again
            self.phase_steps = 0

    def _pick(self, obs, sub, pos, R, objs):
        c = objs[sub.target]["position"]
        cube_yaw = _wrap_quarter(_yaw_of(quat_to_matrix(objs[sub.target]["quat"])))
        held = self._holding(obs, sub.target)
        if self.phase == 0:  # above the cube, gripper open, yaw aligned
            goal = np.array([c[0], c[1], self.approach_h])
            if self.follow:  # re-align from where the hand is: rise only to clear the cube, not to the approach
                goal[2] = float(np.clip(pos[2], c[2] + self.CLEAR_DZ, self.approach_h))
            self.grasp_yaw = cube_yaw
            # descend only once nearly above: travel at approach height
            at_height = (c[2] < pos[2] < goal[2] + 0.03) if self.follow else abs(pos[2] - goal[2]) < 0.03
            if np.linalg.norm(pos[:2] - c[:2]) < 0.012 and abs(_yaw_of(R) - cube_yaw) < 0.06 and at_height:
                self._next_phase()
            return self._action(pos, R, goal, cube_yaw, grip=0.0, fast=True)
        if self.phase == 1:  # straight down to the grasp height
            goal = np.array([c[0], c[1], c[2] + self.grasp_dz])
            if abs(pos[2] - goal[2]) < 0.006 and np.linalg.norm(pos[:2] - c[:2]) < 0.01:
                self._next_phase()
            if self.phase_steps > 25:  # stuck: start over
                self.phase = 0
                self.phase_steps = 0
            return self._action(pos, R, goal, self.grasp_yaw, grip=0.0, fast=False)
        if self.phase == 2:  # close
            if self.phase_steps >= self.close_steps:
                if held:
                    self._next_phase()
                else:  # missed: open and retry
                    self.phase = 0
                    self.phase_steps = 0
                    return self._action(pos, R, pos + [0, 0, 0.03], self.grasp_yaw, grip=0.0, fast=False)
            return self._action(pos, R, pos, self.grasp_yaw, grip=1.0, fast=False, noise=False)
        # phase 3: lift
        goal = np.array([pos[0], pos[1], self.carry_h])
        if not held:
            self.phase = 0
            self.phase_steps = 0
            return self._action(pos, R, goal, self.grasp_yaw, grip=0.0, fast=False)
        if abs(pos[2] - self.carry_h) < 0.02:
            self._next_sub()
        return self._action(pos, R, goal, _yaw_of(R), grip=1.0, fast=True)

    def _holding(self, obs, cube) -> bool:
        st = obs["state"]
        return bool(st.get("held", {}).get(cube, False))

    def _place(self, obs, sub, pos, R, objs):
        t = objs[sub.target]["position"]
        prev_cube = self.plan[self.sub - 1].target
        if self.phase <= 1 and not self._holding(obs, prev_cube):
            # dropped on the way: go back and pick it again
            self.sub -= 1
            self.phase = 0
            self.phase_steps = 0
            return self._action(pos, R, np.array([pos[0], pos[1], self.carry_h]), _yaw_of(R), 0.0, True)
        over = np.array([t[0] + sub.offset[0], t[1] + sub.offset[1], self.carry_h])
        yaw = _yaw_of(R)
        if self.phase == 0:  # carry over the container
            if np.linalg.norm(pos[:2] - over[:2]) < 0.02:
                self._next_phase()
            return self._action(pos, R, over, yaw, grip=1.0, fast=True)
        if self.phase == 1:  # lower into it
            goal = np.array([over[0], over[1], self.release_h])
            if abs(pos[2] - goal[2]) < 0.015:
                self._next_phase()
            return self._action(pos, R, goal, yaw, grip=1.0, fast=False)
        if self.phase == 2:  # open
            if self.phase_steps >= 3:
                self._next_phase()
            return self._action(pos, R, pos, yaw, grip=0.0, fast=False, noise=False)
        # phase 3: retreat up
        goal = np.array([pos[0], pos[1], self.carry_h])
        if abs(pos[2] - goal[2]) < 0.03:
            self._next_sub()
        return self._action(pos, R, goal, yaw, grip=0.0, fast=True)

    def _goto(self, obs, sub, pos, R):
        prev_cube = self.plan[self.sub - 1].target
        if not self._holding(obs, prev_cube):
            self.sub -= 1
            self.phase = 0
            self.phase_steps = 0
            return self._action(pos, R, np.array([pos[0], pos[1], self.carry_h]), _yaw_of(R), 0.0, True)
        err = np.linalg.norm(sub.goal - pos)
        return self._action(pos, R, sub.goal, _yaw_of(R), grip=1.0, fast=err > 0.05, noise=err > 0.03)

    def _action(self, pos, R, goal, yaw, grip, fast, noise=True) -> np.ndarray:
        d = np.asarray(goal, dtype=np.float64) - pos
        vmax = self.v_fast if fast else self.v_slow
        n = float(np.linalg.norm(d))
        if n > vmax:
            d *= vmax / n
        if noise and self.sigma > 0:
            d = d + self.rng.normal(0.0, self.sigma, 3) * min(1.0, n / 0.02)
        d = np.clip(d, -self.max_translation, self.max_translation)
        R_goal = rot_z(yaw) @ DOWN
        dr = so3_log(R_goal @ R.T)
        ang = np.linalg.norm(dr)
        lim = min(self.max_rotation, 0.2)
        if ang > lim:
            dr *= lim / ang
        self._last_grip = float(grip)
        return np.concatenate([d, dr, [grip]]).astype(np.float32)


class ApproachPerturbation:
    """DART-style disturbance of the EXECUTED actions (Laskey et al., 2017): the expert's clean
    action is what a dataset records, a drifted one is what the arm does. Without it every
    demonstration stays on the expert's path, so a learned policy never sees itself off course near
    the object, nor the correction from there (measured here: closed-loop grasps 2-8 cm beside the
    cube, with the policy's own subgoal read-out near zero there).

    Per episode, drawn from ``seed``: with probability ``prob`` a window of 3-10 steps starting in
    steps 0-14, during which an AR(1) drift (coefficient 0.7, per-step std ``sigma_m`` x U[0.5, 1])
    is added to the executed x, y translation; only while the expert's gripper command is open, so
    grasps and carries are never disturbed."""

    def __init__(self, seed: int, sigma_m: float = 0.012, prob: float = 1.0) -> None:
        rng = np.random.default_rng([int(seed), 104729])
        self.rng = rng
        self.active = bool(rng.random() < prob) and sigma_m > 0
        self.start = int(rng.integers(0, 15))
        self.stop = self.start + int(rng.integers(3, 11))
        self.sigma = float(sigma_m) * float(rng.uniform(0.5, 1.0))
        self.drift = np.zeros(2)

    def apply(self, step: int, action: np.ndarray) -> np.ndarray:
        """The action to execute at ``step`` (``action`` itself is left unchanged)."""
        if not self.active or not (self.start <= step < self.stop) or action[6] > 0.5:
            return action
        self.drift = 0.7 * self.drift + self.rng.normal(0.0, self.sigma, 2)
        out = np.array(action, dtype=np.float32, copy=True)
        out[:2] += self.drift
        return out


def run_expert_episode(
    env,
    task,
    seed: int,
    max_steps: Optional[int] = None,
    noise: bool = True,
    on_step=None,
    perturb: Optional[ApproachPerturbation] = None,
):
    """Roll out the scripted expert; returns ``(success, steps, last_obs)``.

    ``on_step(obs, action)`` is called for every control step before the action is applied (the
    pair a dataset records: always the expert's own action). With ``perturb``, the arm executes
    ``perturb.apply(step, action)`` instead (see :class:`ApproachPerturbation`). Stops at
    success, at an irrecoverable failure or at the step limit.
    """
    obs = env.reset(seed, task=task)
    task = env.task
    expert = ScriptedExpert(
        seed=seed, noise=noise, max_translation=env.max_translation_step, max_rotation=env.max_rotation_step
    )
    expert.reset(obs)
    limit = int(max_steps or task.max_steps)
    steps = 0
    success = bool(obs["success"])
    while not success and steps < limit:
        action = expert.act(obs)
        if on_step is not None:
            on_step(obs, action)
        obs = env.step(action if perturb is None else perturb.apply(steps, action))
        steps += 1
        success = bool(obs["success"])
        if task.failed(env):
            break
    return success, steps, obs


def expert_plan(env, expert: ScriptedExpert, obs: dict, horizon: int) -> np.ndarray:
    """The expert's own next ``horizon`` actions from ``env``'s current state (``obs`` its observation):
    float32 [horizon, 7]. A copy of ``expert`` drives ``env.lookahead()``, so neither the episode nor
    ``expert`` itself advances, and the plan's first action is the one ``expert.act(obs)`` returns next.
    Past success or an irrecoverable failure the plan holds still with its last gripper command, as
    training pads a demonstration's last chunks."""
    import copy

    if horizon < 1:
        raise ValueError("horizon must be >= 1")
    e = copy.deepcopy(expert)
    out = np.zeros((horizon, 7), np.float32)
    n = 0
    with env.lookahead():
        o = obs
        while n < horizon:
            a = e.act(o)
            out[n] = a
            n += 1
            if n == horizon:
                break
            o = env.step(a)
            if o["success"] or env.task.failed(env):
                break
    out[n:, 6] = out[n - 1, 6]
    return out
