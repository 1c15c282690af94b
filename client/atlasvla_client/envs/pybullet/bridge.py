"""Closed-loop episodes: simulator <-> policy, through any :class:`~atlasvla_client.protocol.EpisodeClient`
(the gRPC :class:`~atlasvla_client.client.PolicyClient`, or an in-process policy adapter).

Protocol per episode::

    StartEpisode(instruction, env.intrinsics, env.hand_to_camera, robot_id, seed)
    open a step session (StreamSteps)
    for t = 0, 1, ...:                       # every control step
        if executor.needs_inference(t):      # a new chunk is needed
            session.step(t, wrist rgb, depth, ee_pose, gripper, joints) -> chunk of 16 actions
            executor.add_chunk(chunk)
        else:                                # the executor still runs an earlier chunk
            session.observe(t, ...)          # memory update only, no actions
        env.step(executor.action_for(t))
        stop on task success, irrecoverable failure, or max_steps
    EndEpisode(success)

(the loop itself is :func:`atlasvla_client.envs.closed_loop.drive_episode`, shared with the LIBERO bridge). The
service contract numbers steps by environment step and requires every step in order
(``step_index`` 0, 1, 2, ...), so a frame goes to the policy at EVERY control step: the policy's
memory sees every frame, and the executor decides which steps need a new chunk (open loop: a fresh
chunk every ``open_loop_steps`` steps).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Callable, Dict, List, Optional

import numpy as np

from atlasvla_client.envs.closed_loop import drive_episode
from atlasvla_client.latency import latency_summary
from atlasvla_client.protocol import EpisodeClient

from .video import compose_frame, save_video

if TYPE_CHECKING:
    from atlasvla_client.executor import ActionChunkExecutor


__all__ = ["EpisodeResult", "run_episode"]


def _jsonable(x: Any) -> Any:
    """Task state -> plain JSON types (arrays become lists, numpy scalars Python numbers)."""
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, np.generic):
        return x.item()
    return x


@dataclass
class EpisodeResult:
    """Outcome of one closed-loop episode.

    ``latencies``: client-measured round trip of every policy call, milliseconds.
    ``server_latencies``: the server's ``timing.total_ms`` per call when reported.
    ``frames``: composed wrist | third-person RGB frames (only with ``record=True``).
    ``task_state``: the task's bookkeeping when the episode ended (``Task.state()``, JSON-friendly:
    e.g. which cubes entered the tray in which order), to tell failure modes apart.
    """

    success: bool
    steps: int
    latencies: List[float] = field(default_factory=list)
    frames: List[np.ndarray] = field(default_factory=list)
    server_latencies: List[float] = field(default_factory=list)
    inference_steps: List[int] = field(default_factory=list)
    instruction: str = ""
    task: str = ""
    seed: int = 0
    episode_id: str = ""
    failed_early: bool = False
    video_path: Optional[str] = None
    summary: Any = None
    wall_s: float = 0.0
    task_state: dict = field(default_factory=dict)

    def latency_percentiles(self) -> Dict[str, float]:
        """:func:`~atlasvla_client.latency.latency_summary` of ``latencies`` ({} when there are none)."""
        return latency_summary(self.latencies) if self.latencies else {}


def _default_executor(client: Any) -> ActionChunkExecutor:
    from atlasvla_client.executor import ActionChunkExecutor

    info = getattr(client, "server_info", None)
    if callable(info):  # a PolicyClient: the served checkpoint's own execute_steps
        return ActionChunkExecutor.for_server(info())
    return ActionChunkExecutor(mode="open_loop", open_loop_steps=8)


def run_episode(
    client: EpisodeClient,
    env: Any,
    task: Any,
    seed: int,
    executor: Optional[ActionChunkExecutor] = None,
    max_steps: Optional[int] = None,
    record: bool = False,
    *,
    video_path: Optional[str] = None,
    fps: float = 10.0,
    send_depth: bool = True,
    robot_id: str = "sim",
    policy_seed: Optional[int] = None,
    stop_on_failure: bool = True,
    on_step: Optional[Callable[[int, dict, np.ndarray], None]] = None,
) -> EpisodeResult:
    """Run one closed-loop episode of ``task`` (name or Task) in ``env`` against ``client``.

    Args:
        client: the policy, e.g. a PolicyClient (see :class:`~atlasvla_client.protocol.EpisodeClient`).
        env: a :class:`~atlasvla_client.envs.pybullet.env.PandaTabletopEnv` (with wrist rendering on).
        task: task name or :class:`~atlasvla_client.envs.pybullet.tasks.Task` instance.
        seed: layout seed (the env reset); ``policy_seed`` (default: ``seed``) seeds the server's noise.
        executor: ActionChunkExecutor (or equivalent); default open loop, ``ServerInfo.execute_steps`` of
            the chunk's actions when ``client`` has ``server_info()`` (a PolicyClient), else 8.
        max_steps: step limit; default the task's ``max_steps``.
        record: keep composed wrist | third-person frames in ``result.frames``.
        video_path: with ``record``, also write them as MP4/GIF (``save_video``).
        send_depth: send the rendered depth (float32 metres) with every frame.
        stop_on_failure: end early once the task reports an irrecoverable failure.
        on_step: ``on_step(t, obs, action)`` before every env step.
    """
    if not getattr(env, "render_wrist_enabled", True):
        raise ValueError("run_episode needs an env that renders the wrist camera (render_wrist=True)")
    t_start = time.perf_counter()
    executor = _default_executor(client) if executor is None else executor
    executor.reset()
    obs = env.reset(seed, task=task)
    task_obj = env.task
    limit = int(max_steps if max_steps is not None else task_obj.max_steps)
    loop = drive_episode(
        client,
        env,
        executor,
        obs,
        seed=int(seed if policy_seed is None else policy_seed),
        robot_id=robot_id,
        max_steps=limit,
        send_depth=send_depth,
        frame=(lambda o: compose_frame(o["rgb"], env.third_person_rgb())) if record else None,
        failed=(lambda o: bool(task_obj.failed(env))) if stop_on_failure else None,
        on_step=on_step,
    )
    result = EpisodeResult(
        success=loop.success,
        steps=loop.steps,
        latencies=loop.latencies,
        frames=loop.frames,
        server_latencies=loop.server_latencies,
        inference_steps=loop.inference_steps,
        instruction=env.instruction,
        task=getattr(task_obj, "name", str(task)),
        seed=int(seed),
        episode_id=loop.episode_id,
        failed_early=loop.failed_early,
        summary=loop.summary,
    )
    result.task_state = _jsonable(task_obj.state())
    if record and video_path:
        result.video_path = save_video(video_path, result.frames, fps=fps)
    result.wall_s = time.perf_counter() - t_start
    return result
