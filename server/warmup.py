"""Throwaway steps after loading, before the server reports SERVING.

The first call of each ONNX Runtime graph (and torch's first kernels, CUDA's kernel selection on a GPU) costs
several times a steady step; without a warm-up the first robots on a fresh replica pay it, e.g. right after a rolling
restart. `warm_up` runs the kinds of step the server will run (with and without sensor depth, one episode and a batch of
two) on episodes of its own, which are then dropped: the served
episodes start from fresh states and seeded noise, so their actions do not depend on it.
"""

from __future__ import annotations

import logging
import time

import numpy as np

from atlasvla.model.policy import AtlasPolicy, EpisodeSpec, Observation, PolicyState

__all__ = ["warm_up"]

log = logging.getLogger("atlasvla.server.warmup")


def _spec(policy: AtlasPolicy, seed: int) -> EpisodeSpec:
    s = int(policy.config.image_size)
    f = s / 2 / np.tan(np.radians(30))
    return EpisodeSpec("warm up", f, f, s / 2, s / 2, s, s, np.eye(4, dtype=np.float32), seed=seed)


def _obs(policy: AtlasPolicy, depth: bool, rng: np.random.Generator) -> Observation:
    s = int(policy.config.image_size)
    pose = np.eye(4)
    pose[:3, 3] = [0.45, 0.0, 0.3]
    pose[:3, :3] = np.diag([1.0, -1.0, -1.0])  # looking down at a table 0.3 m away
    d = np.full((s, s), 0.3, np.float32) if depth else None
    return Observation(rgb=rng.integers(0, 256, (s, s, 3), dtype=np.uint8), ee_pose=pose, gripper=0.0, step=0, depth=d)


def warm_up(policy: AtlasPolicy, max_batch: int) -> float:
    """Run the warm-up steps on `policy`; returns the longest one's wall time in seconds (the total is logged)."""
    rng = np.random.default_rng(0)
    t0 = time.perf_counter()
    longest = 0.0
    # each graph once: perception with sensor depth, perception estimating it, the one-episode and the batched
    # sampler, both retrievals and both memory updates (a chunk's step does everything a memory-only one does)
    kinds = [(1, True), (1, False)] + ([(2, False)] if max_batch > 1 else [])
    for batch, depth in kinds:
        state = PolicyState.stack([policy.new_state([_spec(policy, i)]) for i in range(batch)])
        t_step = time.perf_counter()
        policy.step(state, [_obs(policy, depth, rng) for _ in range(batch)], sample=True)
        longest = max(longest, time.perf_counter() - t_step)
    ms = (time.perf_counter() - t0) * 1e3
    log.info("warmed up in %.0f ms (%d throwaway steps, the longest %.0f ms)", ms, len(kinds), longest * 1e3)
    return longest
