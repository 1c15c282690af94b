"""Simulator throughput: ``python -m atlasvla_client.envs.pybullet.bench [--frames N] [--episodes N]``.

Prints wrist-camera render fps (RGB + depth, TinyRenderer) at 224 and 128 px, the control-step
rate with and without rendering, and the scripted expert's success rate and episode lengths.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from .env import PandaTabletopEnv
from .expert import run_expert_episode
from .tasks import task_names


def render_fps(image_size: int, frames: int = 60) -> dict:
    env = PandaTabletopEnv("pick-place", image_size=image_size)
    try:
        env.reset(0)
        env.render_times.clear()
        t = time.perf_counter()
        for _ in range(frames):
            env.render_wrist()
        dt = (time.perf_counter() - t) / frames
        t = time.perf_counter()
        for i in range(frames // 2):
            env.step([0.0, 0.01 if i % 2 else -0.01, 0.0, 0, 0, 0, 0])
        step_dt = (time.perf_counter() - t) / (frames // 2)
        return dict(
            image_size=image_size,
            render_fps=1.0 / dt,
            render_max_s=max(env.render_times),
            control_steps_per_s=1.0 / step_dt,
        )
    finally:
        env.close()


def expert_stats(task: str, episodes: int = 20) -> dict:
    env = PandaTabletopEnv(task, image_size=64, render_wrist=False)
    try:
        t = time.perf_counter()
        res = [run_expert_episode(env, task, seed)[:2] for seed in range(episodes)]
        steps = [n for _, n in res]
        return dict(
            task=task,
            success_rate=float(np.mean([ok for ok, _ in res])),
            steps_mean=float(np.mean(steps)),
            steps_min=int(min(steps)),
            steps_max=int(max(steps)),
            seconds_per_episode_no_render=(time.perf_counter() - t) / episodes,
        )
    finally:
        env.close()


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m atlasvla_client.envs.pybullet.bench")
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--episodes", type=int, default=20)
    args = ap.parse_args(argv)
    out = dict(
        render=[render_fps(s, args.frames) for s in (224, 128)],
        expert=[expert_stats(t, args.episodes) for t in task_names()],
    )
    print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
