"""An in-process stand-in for `atlasvla_client.PolicyClient`: the same duck-typed interface the
simulator bridge uses (start_episode / stream -> step, observe / end_episode), backed directly by an
`AtlasPolicy`. Used by `atlasvla eval --checkpoint` so evaluation needs no server; `--target`
evaluates through the real gRPC service instead.
"""

from __future__ import annotations

import secrets
import time
from dataclasses import dataclass, field

import numpy as np

from atlasvla.model.policy import AtlasPolicy, EpisodeSpec, Observation


@dataclass
class LocalStepResult:
    actions: np.ndarray  # float32 [chunk, 7]
    action_steps: np.ndarray  # int64 [chunk]
    timing: dict = field(default_factory=dict)


@dataclass
class _Episode:
    episode_id: str
    state: object
    started: float
    next_step: int = 0
    latencies: list = field(default_factory=list)


class LocalSession:
    def __init__(self, client: "LocalPolicyClient", episode_id: str) -> None:
        self._c, self._id = client, episode_id

    def step(self, step_index, rgb, *, ee_pose, gripper, depth=None, joint_positions=(), timestamp=None):
        return self._c.step(self._id, step_index, rgb, ee_pose=ee_pose, gripper=gripper, depth=depth)

    def observe(self, step_index, rgb, *, ee_pose, gripper, depth=None, joint_positions=(), timestamp=None):
        return self._c.step(self._id, step_index, rgb, ee_pose=ee_pose, gripper=gripper, depth=depth, sample=False)

    def close(self) -> None:
        pass


class LocalPolicyClient:
    def __init__(self, policy: AtlasPolicy) -> None:
        self.policy = policy
        self._eps: dict[str, _Episode] = {}

    def start_episode(self, instruction, intrinsics, hand_to_camera, robot_id="", seed=0) -> _Episode:
        i = intrinsics
        spec = EpisodeSpec(
            instruction,
            float(i["fx"]),
            float(i["fy"]),
            float(i["cx"]),
            float(i["cy"]),
            int(i["width"]),
            int(i["height"]),
            np.asarray(hand_to_camera, np.float64),
            int(seed),
        )
        ep = _Episode(secrets.token_urlsafe(12), self.policy.new_state([spec]), time.perf_counter())
        self._eps[ep.episode_id] = ep
        return ep

    def stream(self, episode_id: str) -> LocalSession:
        return LocalSession(self, episode_id)

    def step(self, episode_id, step_index, rgb, *, ee_pose, gripper, depth=None, sample=True, **_):
        ep = self._eps[episode_id]
        if step_index != ep.next_step:
            raise ValueError(f"step_index {step_index} != expected {ep.next_step}")
        t0 = time.perf_counter()
        out = self.policy.step(
            ep.state,
            [
                Observation(
                    np.asarray(rgb),
                    np.asarray(ee_pose),
                    float(gripper),
                    int(step_index),
                    None if depth is None else np.asarray(depth, np.float32),
                )
            ],
            sample=sample,
        )
        ep.state = out.state
        ep.next_step += 1
        ms = (time.perf_counter() - t0) * 1e3
        if sample:
            ep.latencies.append(ms)
        n = out.actions.shape[1]
        return LocalStepResult(
            out.actions[0],
            np.arange(step_index, step_index + n, dtype=np.int64),
            {"total_ms": ms, "model_ms": out.model_ms},
        )

    def end_episode(self, episode_id, success=None) -> dict:
        ep = self._eps.pop(episode_id)
        return {"steps": ep.next_step, "duration_s": time.perf_counter() - ep.started}
