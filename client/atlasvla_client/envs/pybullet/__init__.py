"""Simulator bridge (optional extra ``atlasvla-client[pybullet]``: pybullet, opencv, imageio, pillow).

A pybullet Franka Panda tabletop with a wrist camera (:mod:`.env`), memory-dependent tasks
(:mod:`.tasks`), scripted experts (:mod:`.expert`) and the closed-loop episode runner that talks to a
policy server (:mod:`.bridge`). Never imports torch.
"""

from .bridge import EpisodeResult, run_episode
from .env import CameraIntrinsics, PandaTabletopEnv, RenderTimeoutError
from .expert import ScriptedExpert, run_expert_episode
from .tasks import TASKS, Task, make_task, task_names

__all__ = [
    "CameraIntrinsics",
    "PandaTabletopEnv",
    "RenderTimeoutError",
    "ScriptedExpert",
    "run_expert_episode",
    "TASKS",
    "Task",
    "make_task",
    "task_names",
    "EpisodeResult",
    "run_episode",
]
