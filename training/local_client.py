"""An in-process policy client: :class:`LocalPolicyClient` implements
:class:`atlasvla_client.protocol.EpisodeClient` (start_episode / stream -> step, observe / end_episode)
directly on an :class:`~atlasvla.model.policy.AtlasPolicy`, without a server. `atlasvla eval
--checkpoint` evaluates through it; `--target` evaluates through the gRPC service, with the same work
per step (a full step where the executor needs a chunk, a memory-only step elsewhere).
"""

from __future__ import annotations

import secrets
import time
from dataclasses import dataclass, field
from typing import Any, Dict, List, Optional

import numpy as np

from atlasvla.model.policy import AtlasPolicy, EpisodeSpec, Observation, PolicyState
from atlasvla_client.requests import StepInput

__all__ = ["LocalPolicyClient", "LocalSession", "LocalStepResult"]


@dataclass
class LocalStepResult:
    """``actions`` float32 [chunk, 7] (chunk 0 for a memory-only step), ``action_steps`` int64 [chunk],
    ``timing``: ``total_ms`` (the policy call) and ``model_ms``, milliseconds."""

    actions: np.ndarray
    action_steps: np.ndarray
    timing: Dict[str, float] = field(default_factory=dict)


@dataclass
class LocalEpisode:
    """An episode of a :class:`LocalPolicyClient`: its policy state and the next expected step."""

    episode_id: str
    state: PolicyState
    started: float
    next_step: int = 0
    latencies: List[float] = field(default_factory=list)


class LocalSession:
    """The step session of one :class:`LocalPolicyClient` episode."""

    def __init__(self, client: LocalPolicyClient, episode_id: str) -> None:
        self._c, self._id = client, episode_id

    def step(self, inp: StepInput, /) -> LocalStepResult:
        """Memory update and an action chunk."""
        return self._c.run_step(self._id, inp, sample=True)

    def observe(self, inp: StepInput, /) -> LocalStepResult:
        """Memory update only (no sampling; the result has no actions)."""
        return self._c.run_step(self._id, inp, sample=False)

    def close(self) -> None:
        """Nothing to release in process."""


class LocalPolicyClient:
    """Episodes of ``policy`` stepped in this process, one observation at a time."""

    def __init__(self, policy: AtlasPolicy) -> None:
        self.policy = policy
        self._eps: Dict[str, LocalEpisode] = {}

    def start_episode(
        self, instruction: str, intrinsics: Any, hand_to_camera: Any, robot_id: str = "", seed: int = 0
    ) -> LocalEpisode:
        """A new episode; ``intrinsics`` a mapping with ``fx, fy, cx, cy, width, height`` (pixels),
        ``hand_to_camera`` the camera pose in the end-effector frame (4x4, metres)."""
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
        ep = LocalEpisode(secrets.token_urlsafe(12), self.policy.new_state([spec]), time.perf_counter())
        self._eps[ep.episode_id] = ep
        return ep

    def stream(self, episode_id: str) -> LocalSession:
        """The episode's step session."""
        return LocalSession(self, episode_id)

    def run_step(self, episode_id: str, inp: StepInput, *, sample: bool) -> LocalStepResult:
        """Step the episode's policy state with ``inp``; ``sample=False`` updates the memory only."""
        ep = self._eps[episode_id]
        if inp.step_index != ep.next_step:
            raise ValueError(f"step_index {inp.step_index} != expected {ep.next_step}")
        t0 = time.perf_counter()
        obs = Observation(
            np.asarray(inp.rgb),
            np.asarray(inp.ee_pose),
            float(inp.gripper),
            int(inp.step_index),
            None if inp.depth is None else np.asarray(inp.depth, np.float32),
        )
        out = self.policy.step(ep.state, [obs], sample=sample)
        ep.state = out.state
        ep.next_step += 1
        ms = (time.perf_counter() - t0) * 1e3
        if sample:
            ep.latencies.append(ms)
        n = out.actions.shape[1]
        return LocalStepResult(
            out.actions[0],
            np.arange(inp.step_index, inp.step_index + n, dtype=np.int64),
            {"total_ms": ms, "model_ms": out.model_ms},
        )

    def end_episode(self, episode_id: str, success: Optional[bool] = None) -> Dict[str, float]:
        """Forget the episode; returns ``steps`` and ``duration_s`` (seconds)."""
        ep = self._eps.pop(episode_id)
        return {"steps": ep.next_step, "duration_s": time.perf_counter() - ep.started}
