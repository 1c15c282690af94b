"""One closed-loop episode through the policy service, for any simulator bridge (pybullet, LIBERO).

The loop every bridge runs::

    StartEpisode(instruction, intrinsics, T_h2e, robot_id, seed); open a step session (StreamSteps)
    for t = 0, 1, ...:                   # every control step
        step(...) when the executor needs a new chunk, else observe(...)   # the memory sees every frame
        env.step(executor.action_for(t))
        stop on success, on `failed(obs)`, or at max_steps
    EndEpisode(success)

The simulator or robot side is an :class:`~atlasvla_client.envs.environment.Environment`: ``env.instruction``,
``env.intrinsics``, ``env.hand_to_camera`` and ``env.step(action) -> obs``, where ``obs`` holds ``rgb``,
``depth`` (metres), ``ee_pose`` (4x4, base frame), ``gripper``, ``joints`` and ``success``.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Callable, Dict, List, Optional

import numpy as np

from atlasvla_client.envs.environment import Environment
from atlasvla_client.protocol import EpisodeClient
from atlasvla_client.requests import StepInput

if TYPE_CHECKING:
    from atlasvla_client.executor import ActionChunkExecutor

log = logging.getLogger(__name__)

__all__ = ["LoopRecord", "drive_episode"]


@dataclass
class LoopRecord:
    """What the loop records. ``latencies``: client round trip of every step / observe call, ms;
    ``server_latencies``: the server's ``timing.total_ms`` of each (when reported); ``inference_steps``: the
    steps that took a new chunk; ``frames``: what ``frame(obs)`` made of every observation (when recording)."""

    success: bool = False
    steps: int = 0
    latencies: List[float] = field(default_factory=list)
    server_latencies: List[float] = field(default_factory=list)
    inference_steps: List[int] = field(default_factory=list)
    frames: List[np.ndarray] = field(default_factory=list)
    episode_id: str = ""
    failed_early: bool = False
    summary: Any = None  # EndEpisode's answer


def drive_episode(
    client: EpisodeClient,
    env: Environment,
    executor: "ActionChunkExecutor",
    obs: Dict[str, Any],
    *,
    seed: int,
    robot_id: str,
    max_steps: int,
    send_depth: bool = True,
    frame: Optional[Callable[[Dict[str, Any]], np.ndarray]] = None,
    failed: Optional[Callable[[Dict[str, Any]], bool]] = None,
    on_step: Optional[Callable[[int, Dict[str, Any], np.ndarray], None]] = None,
) -> LoopRecord:
    """Run the loop from observation ``obs`` (the env already reset) for at most ``max_steps`` steps.

    seed: the server's action-noise seed. frame: records ``frame(obs)`` of every observation when given.
    failed: ``failed(obs)`` after an unsuccessful step ends the episode early (``failed_early``).
    on_step: ``on_step(t, obs, action)`` before every env step."""
    rec = LoopRecord(success=bool(obs["success"]))
    ep = client.start_episode(
        env.instruction, env.intrinsics.as_dict(), env.hand_to_camera, robot_id=robot_id, seed=int(seed)
    )
    rec.episode_id = str(ep.episode_id)
    session = client.stream(ep.episode_id)
    if frame is not None:
        rec.frames.append(frame(obs))
    try:
        t = 0
        while not rec.success and t < max_steps:
            inp = StepInput(
                t,
                obs["rgb"],
                ee_pose=obs["ee_pose"],
                gripper=float(obs["gripper"]),
                depth=obs["depth"] if send_depth else None,
                joint_positions=[float(q) for q in obs["joints"]],
            )
            need = executor.needs_inference(t)
            t0 = time.perf_counter()
            res = session.step(inp) if need else session.observe(inp)
            rec.latencies.append((time.perf_counter() - t0) * 1e3)
            if "total_ms" in res.timing:
                rec.server_latencies.append(float(res.timing["total_ms"]))
            if need:
                executor.add_chunk(np.asarray(res.action_steps), np.asarray(res.actions, dtype=np.float64))
                rec.inference_steps.append(t)
            action = np.asarray(executor.action_for(t), dtype=np.float64)
            if on_step is not None:
                on_step(t, obs, action)
            obs = env.step(action)
            t += 1
            rec.steps = t
            rec.success = bool(obs["success"])
            if frame is not None:
                rec.frames.append(frame(obs))
            if failed is not None and not rec.success and failed(obs):
                rec.failed_early = True
                break
    finally:
        try:
            session.close()
        except Exception:  # the episode's outcome matters more than a half-closed stream
            log.exception("closing the stream session of %s failed", ep.episode_id)
        try:
            rec.summary = client.end_episode(ep.episode_id, success=rec.success)
        except Exception:
            log.exception("EndEpisode failed for %s", ep.episode_id)
    return rec
