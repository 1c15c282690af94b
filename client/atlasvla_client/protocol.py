"""What a closed-loop controller needs of a policy client, as typing protocols.

:class:`EpisodeClient` is implemented by the gRPC :class:`~atlasvla_client.client.PolicyClient` and by
in-process stand-ins (``atlasvla.training.local_client.LocalPolicyClient``), so the simulator bridge
(:func:`atlasvla_client.envs.pybullet.bridge.run_episode`) does the same work per step with either.
"""

from __future__ import annotations

from typing import Any, Mapping, Protocol

import numpy as np

from atlasvla_client.requests import StepInput

__all__ = ["EpisodeClient", "EpisodeHandle", "EpisodeSession", "StepReply"]


class StepReply(Protocol):
    """The result of a step: ``actions`` float ``[N, D]``, ``action_steps`` int ``[N]`` (the
    environment step of each action) and server ``timing`` in milliseconds (``total_ms`` when known).
    A memory-only step (``observe``) has N = 0."""

    @property
    def actions(self) -> np.ndarray: ...

    @property
    def action_steps(self) -> np.ndarray: ...

    @property
    def timing(self) -> Mapping[str, float]: ...


class EpisodeHandle(Protocol):
    """What ``start_episode`` returns: at least the episode's id."""

    @property
    def episode_id(self) -> str: ...


class EpisodeSession(Protocol):
    """A stream of steps of one episode, in order of ``step_index`` (0, 1, 2, ...)."""

    def step(self, inp: StepInput, /) -> StepReply:
        """Send a frame and get an action chunk for it."""
        ...

    def observe(self, inp: StepInput, /) -> StepReply:
        """Send a frame for the episode's memory only (the caller needs no chunk for it)."""
        ...

    def close(self) -> None:
        """Finish the stream."""
        ...


class EpisodeClient(Protocol):
    """Starts episodes, opens their step sessions and ends them."""

    def start_episode(
        self, instruction: str, intrinsics: Any, hand_to_camera: Any, robot_id: str = ..., seed: int = ...
    ) -> EpisodeHandle:
        """``intrinsics``: ``fx, fy, cx, cy, width, height`` (pixels); ``hand_to_camera``: camera pose
        in the end-effector frame (rigid 4x4, metres); ``seed`` seeds the policy's action noise."""
        ...

    def stream(self, episode_id: str) -> EpisodeSession:
        """A step session for the episode."""
        ...

    def end_episode(self, episode_id: str, success: bool | None = None) -> object:
        """End the episode with the controller's judgement of success (if known)."""
        ...
