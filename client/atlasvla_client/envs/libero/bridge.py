"""One LIBERO episode against a policy service, through any :class:`~atlasvla_client.protocol.EpisodeClient`.

Protocol per episode (the same as the pybullet bridge, :mod:`atlasvla_client.envs.pybullet.bridge`)::

    env.reset(init_state)                    # the official initial state
    env.settle(num_steps_wait)               # no-op steps, gripper open: objects drop to rest
    StartEpisode(instruction, env.intrinsics, env.hand_to_camera, robot_id, seed)
    open a step session (StreamSteps)
    for t = 0, 1, ... < max_steps:           # every control step after settling
        if executor.needs_inference(t):
            session.step(t, wrist rgb, depth, ee_pose, gripper, joints) -> chunk
            executor.add_chunk(chunk)
        else:
            session.observe(t, ...)          # memory update only
        env.step(executor.action_for(t))     # DELTA_EE -> OSC_POSE (see .actions)
        stop once the simulator reports success
    EndEpisode(success)

The settling steps are not episode steps: the policy's step 0 is the first frame after them, and
``max_steps`` counts policy steps only (LIBERO's published evaluations run ``max_steps + num_steps_wait``
simulator steps the same way). Success is the task's goal predicate, checked after every step.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Callable, Dict, List, Optional

import numpy as np
import numpy.typing as npt

from atlasvla_client.envs.closed_loop import drive_episode
from atlasvla_client.latency import latency_summary
from atlasvla_client.protocol import EpisodeClient

if TYPE_CHECKING:
    from atlasvla_client.executor import ActionChunkExecutor

    from .env import LiberoEnv


__all__ = ["DEFAULT_NUM_STEPS_WAIT", "LiberoEpisodeResult", "run_libero_episode", "save_video"]

#: No-op control steps after a reset before the episode starts (LIBERO's evaluations use 10).
DEFAULT_NUM_STEPS_WAIT = 10


@dataclass
class LiberoEpisodeResult:
    """Outcome of one LIBERO episode.

    ``steps``: policy steps taken (settling excluded). ``latencies``: client-measured round trip of every
    step and observe call, milliseconds; ``server_latencies``: the server's ``total_ms`` of each.
    ``frames``: upright wrist RGB frames (beside the agentview camera) when recorded.
    """

    suite: str
    task_id: int
    init_state: int
    instruction: str
    success: bool = False
    steps: int = 0
    max_steps: int = 0
    latencies: List[float] = field(default_factory=list)
    server_latencies: List[float] = field(default_factory=list)
    inference_steps: List[int] = field(default_factory=list)
    frames: List[np.ndarray] = field(default_factory=list)
    episode_id: str = ""
    video_path: Optional[str] = None
    wall_s: float = 0.0

    def to_json(self) -> Dict[str, Any]:
        """The results-JSON record of this episode (no frames)."""
        return {
            "suite": self.suite,
            "task_id": self.task_id,
            "init_state": self.init_state,
            "instruction": self.instruction,
            "success": bool(self.success),
            "steps": int(self.steps),
            "max_steps": int(self.max_steps),
            "inferences": len(self.inference_steps),
            "latency_ms": latency_summary(self.latencies),
            "server_latency_ms": latency_summary(self.server_latencies),
            "episode_id": self.episode_id,
            "video": self.video_path,
            "wall_s": round(float(self.wall_s), 3),
        }


def _frame(env: LiberoEnv, rgb: np.ndarray, third_person: bool) -> np.ndarray:
    """The wrist frame, scaled by whole pixels to the agentview height and put beside it when asked."""
    if not third_person:
        return np.asarray(rgb, dtype=np.uint8)
    side = env.third_person_rgb()
    k = max(1, side.shape[0] // rgb.shape[0])
    wrist = np.repeat(np.repeat(np.asarray(rgb, dtype=np.uint8), k, axis=0), k, axis=1)
    h = max(wrist.shape[0], side.shape[0])
    pad = [np.pad(x, ((0, h - x.shape[0]), (0, 0), (0, 0))) for x in (wrist, side)]
    return np.concatenate(pad, axis=1)


def save_video(path: str, frames: List[np.ndarray], fps: float = 20.0) -> str:
    """Write uint8 RGB frames to ``path``: ``.gif`` with imageio's pillow plugin, anything else (``.mp4``)
    with imageio-ffmpeg. Returns ``path``."""
    import imageio.v2 as imageio

    if not frames:
        raise ValueError("no frames to save")
    os.makedirs(os.path.dirname(os.path.abspath(path)) or ".", exist_ok=True)
    if path.lower().endswith(".gif"):
        gif: List[npt.ArrayLike] = [np.asarray(f, dtype=np.uint8) for f in frames]
        imageio.mimsave(path, gif, duration=1000.0 / fps, loop=0)
    else:
        h, w = frames[0].shape[:2]
        # H.264 wants even frame sizes
        even: List[npt.ArrayLike] = [np.asarray(f, dtype=np.uint8)[: h - h % 2, : w - w % 2] for f in frames]
        imageio.mimsave(path, even, fps=fps, macro_block_size=1)
    return path


def run_libero_episode(
    client: EpisodeClient,
    env: LiberoEnv,
    init_state: int,
    max_steps: int,
    executor: Optional[ActionChunkExecutor] = None,
    *,
    num_steps_wait: int = DEFAULT_NUM_STEPS_WAIT,
    send_depth: bool = True,
    robot_id: str = "libero-panda",
    policy_seed: Optional[int] = None,
    record: bool = False,
    third_person: bool = False,
    video_path: Optional[str] = None,
    fps: float = 20.0,
    on_step: Optional[Callable[[int, Dict[str, Any], np.ndarray], None]] = None,
) -> LiberoEpisodeResult:
    """Run official initial state ``init_state`` of ``env``'s task as one closed-loop episode.

    Args:
        client: the policy, e.g. a :class:`~atlasvla_client.client.PolicyClient`.
        env: a :class:`~atlasvla_client.envs.libero.env.LiberoEnv`.
        init_state: index of the task's official initial state.
        max_steps: policy steps before the episode counts as failed.
        executor: an :class:`~atlasvla_client.executor.ActionChunkExecutor`; default open loop, 8 steps.
        num_steps_wait: no-op steps after the reset, before step 0.
        send_depth: send the rendered depth (float32 metres) with every frame.
        policy_seed: seeds the server's action noise (default: ``init_state``).
        record: keep upright wrist frames in ``result.frames`` (with ``third_person``, beside agentview).
        video_path: with ``record``, write the frames as MP4 / GIF.
        on_step: ``on_step(t, obs, action)`` before every env step.
    """
    t_start = time.perf_counter()
    if executor is None:
        from atlasvla_client.executor import ActionChunkExecutor

        executor = ActionChunkExecutor(mode="open_loop", open_loop_steps=8)
    executor.reset()
    result = LiberoEpisodeResult(
        suite=env.suite_name,
        task_id=env.task_id,
        init_state=int(init_state),
        instruction=env.instruction,
        max_steps=int(max_steps),
    )
    env.reset(int(init_state))
    obs = env.settle(num_steps_wait)
    loop = drive_episode(
        client,
        env,
        executor,
        obs,
        seed=int(init_state if policy_seed is None else policy_seed),
        robot_id=robot_id,
        max_steps=result.max_steps,
        send_depth=send_depth,
        frame=(lambda o: _frame(env, o["rgb"], third_person)) if record else None,
        on_step=on_step,
    )
    result.success, result.steps, result.episode_id = loop.success, loop.steps, loop.episode_id
    result.latencies, result.server_latencies = loop.latencies, loop.server_latencies
    result.inference_steps, result.frames = loop.inference_steps, loop.frames
    if record and video_path:
        result.video_path = save_video(video_path, result.frames, fps=fps)
    result.wall_s = time.perf_counter() - t_start
    return result
