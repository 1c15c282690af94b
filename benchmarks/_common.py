"""What the benchmarks share, in one module (each imports it as ``_common``: benchmarks/ is on ``sys.path`` when one
runs as a script): the JSON result (:func:`emit_json`), latency summaries, the machine's matmul roof, and the
synthetic workload (wrist frames, end-effector poses, StartEpisode requests, in-process episode specs and
observations). A benchmark that needs its own workload passes its parameters (recorded results were measured with
them) instead of copying a function."""

from __future__ import annotations

import json
import os
import time
from typing import Any, Callable, Optional

import numpy as np

#: The wrist frame the service benchmarks send, pixels.
SIZE = 224
INSTRUCTION = "put the red cube in the bowl"


# --- results --------------------------------------------------------------------------------------------------


def emit_json(result: dict[str, Any], path: Optional[str]) -> None:
    """Print the JSON result, and write it to ``path`` when given (its folder made)."""
    text = json.dumps(result, indent=2)
    print(text)
    if path:
        os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
        with open(path, "w") as f:
            f.write(text + "\n")


def summary(values: Any) -> dict[str, float]:
    """``latency_summary`` of ``values`` (ms): p50 / p90 / p99 / mean / max; NaN for every key when empty."""
    from atlasvla_client.latency import latency_summary

    return latency_summary(values, empty=float("nan"))


# --- the machine ----------------------------------------------------------------------------------------------


def matmul_gflops(run: Callable[[], Any], n: int, repeats: int) -> dict[str, float]:
    """Median GFLOP/s of ``run``, one n^3 matmul: by the wall clock and by the calling thread's CPU time."""
    for _ in range(3):
        run()
    wall, cpu = [], []
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.thread_time()
        run()
        wall.append(time.perf_counter() - t0)
        cpu.append(time.thread_time() - c0)
    flop = 2 * n**3 / 1e9
    return {"wall": flop / float(np.median(wall)), "cpu": flop / float(np.median(cpu))}


def gemm_roof(threads: int, n: int = 1024, repeats: int = 10, dtype: Any = None) -> dict[str, float]:
    """Median GFLOP/s of an n^3 matmul in ``dtype`` (torch; float32 by default) at ``threads`` torch threads, by
    the wall clock and (1 thread) by the thread's CPU time. The torch thread count is restored after."""
    import torch

    dtype = torch.float32 if dtype is None else dtype
    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        g = torch.Generator().manual_seed(0)
        a, b = (torch.randn(n, n, generator=g).to(dtype) for _ in range(2))
        out = torch.empty(n, n, dtype=dtype)
        return matmul_gflops(lambda: torch.mm(a, b, out=out), n, repeats)
    finally:
        torch.set_num_threads(before)


# --- the workload ---------------------------------------------------------------------------------------------


def synthetic_frames(
    n: int, size: int = SIZE, seed: int = 0, radius: tuple[float, float] = (10.0, 50.0), noise_std: float = 4.0
) -> list[np.ndarray]:
    """Smooth synthetic scenes, uint8 [size, size, 3]: a gradient, six Gaussian blobs of ``radius`` (pixels) and
    pixel noise of ``noise_std`` (none at 0), so JPEGs of them have realistic sizes."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:size, 0:size].astype(np.float32)
    frames = []
    for _ in range(n):
        img = (xx / size)[..., None] * rng.uniform(40, 120, 3)
        for _ in range(6):
            cx, cy, r = rng.uniform(0, size), rng.uniform(0, size), rng.uniform(*radius)
            mask = np.exp(-((xx - cx) ** 2 + (yy - cy) ** 2) / (2 * r * r))
            img = img + mask[..., None] * rng.uniform(0, 200, 3)
        if noise_std > 0:
            img = img + rng.normal(0, noise_std, img.shape)
        frames.append(np.clip(img, 0, 255).astype(np.uint8))
    return frames


def ee_pose(step: int, per_step: tuple[float, float] = (0.002, -0.001), cycle: int = 0) -> np.ndarray:
    """A gripper pointing down that drifts ``per_step`` metres in x and z a step (restarting every ``cycle``
    steps; 0: never), from (0.45, 0, 0.35), base frame: 4x4."""
    s = step % cycle if cycle else step
    T = np.diag([1.0, -1.0, -1.0, 1.0])
    T[:3, 3] = [0.45 + per_step[0] * s, 0.0, 0.35 + per_step[1] * s]
    return T


def hand_to_camera() -> np.ndarray:
    """T_h2e of the benchmarks' wrist camera: 6 cm along y, 3 cm along z of the end-effector frame."""
    T = np.eye(4)
    T[:3, 3] = [0.0, 0.06, 0.03]
    return T


def start_request(seed: int, *, size: int = SIZE, focal_px: float = 200.0, robot_id: str = "") -> Any:
    """A StartEpisodeRequest of the benchmarks' camera (``focal_px``, centred principal point) and instruction."""
    from atlasvla_client._proto import policy_pb2 as pb

    return pb.StartEpisodeRequest(
        instruction=INSTRUCTION,
        intrinsics=pb.Intrinsics(fx=focal_px, fy=focal_px, cx=size / 2, cy=size / 2, width=size, height=size),
        hand_to_camera=pb.Matrix4x4(values=hand_to_camera().reshape(-1).tolist()),
        seed=seed,
        robot_id=robot_id,
    )


def model_spec(i: int, size: int) -> Any:
    """An in-process ``EpisodeSpec`` (60 degree vertical field of view, seed ``i``) for ``AtlasPolicy.new_state``."""
    from atlasvla.model.policy import EpisodeSpec

    f = (size / 2) / np.tan(np.radians(30))
    h2e = np.eye(4)
    h2e[:3, 3] = [0.06, 0, -0.08]
    return EpisodeSpec("put the red cube in the tray", f, f, size / 2, size / 2, size, size, h2e, i)


def model_obs(rng: np.random.Generator, t: int, size: int, depth: bool = True) -> Any:
    """An in-process ``Observation`` at step ``t``: random RGB, depth 0.2-0.5 m (or none), a drifting pose."""
    from atlasvla.model.policy import Observation

    pose = np.eye(4)
    pose[:3, :3] = np.diag([1.0, -1.0, -1.0])
    pose[:3, 3] = [0.4 + 0.005 * t, 0.1 * np.sin(t / 10), 0.3]
    d = rng.uniform(0.2, 0.5, (size, size)).astype(np.float32) if depth else None
    return Observation(rng.integers(0, 256, (size, size, 3), dtype=np.uint8), pose, 0.0, t, d)
