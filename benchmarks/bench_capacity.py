"""The compute bound on robots per server: what one inference worker's steps cost, in process, without transport.

    OMP_NUM_THREADS=1 python benchmarks/bench_capacity.py --onnx .venv/onnx/bundled      # as the service runs it
    OMP_NUM_THREADS=1 python benchmarks/bench_capacity.py --runtime torch --batch 1 4 8 --json out.json

Per batch size B in --batch it times, on one thread, what an inference worker does for B episodes at once, as the
batcher does it (the states stacked, one ``policy.step``, the states unstacked): a batch of memory-only steps
(both memories updated, no chunk) and a batch of full steps (the retrievals and the DDIM loop too), interleaved,
medians over --repeats. Frames are raw 128 x 128 RGB (``--depth`` adds sensor depth, a tilted plane 0.3 m away;
without it the learned depth head runs, as for ``bench_robots.py``'s robots).

From those it derives the most robots the machine's cores could carry at --hz if they did nothing but these
batches, each robot taking a chunk every --execute-steps steps and a memory-only step on the others:

    core-seconds per robot-second = hz * (full_ms + (execute_steps - 1) * memory_ms) / execute_steps / 1000
    robots at full load           = cores / that

No queueing, transport, decoding or event loop is counted, and every core is busy all the time, so a real server
meets a p99 latency bar at well below this number (``bench_robots.py`` measures that); where the bound itself
is below a target, no scheduling can reach the target with this model on this machine. A one-thread 1024^3 matmul
before and after says how fast the machine was meanwhile. Prints a table and the JSON document (also written to
--json).
"""

from __future__ import annotations

import argparse
import os
import platform
import time
from typing import Any

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import numpy as np  # noqa: E402
import torch  # noqa: E402
from _common import emit_json, gemm_roof  # noqa: E402  (benchmarks/ is on sys.path when run as a script)

from atlasvla.model.onnx_runtime import describe  # noqa: E402
from atlasvla.model.policy import DEFAULT_CHECKPOINT, AtlasPolicy, EpisodeSpec, Observation, PolicyState  # noqa: E402

SIZE = 128
INSTRUCTION = "pick up the red cube and place it in the bowl"


class Episodes:
    """B episodes' states, stepped as the batcher steps them (stack, one policy.step, unstack)."""

    def __init__(self, policy: AtlasPolicy, batch: int, depth: bool, seed: int = 0) -> None:
        self.policy, self.depth = policy, depth
        f = SIZE / 2 / np.tan(np.radians(30))
        specs = [
            EpisodeSpec(INSTRUCTION, f, f, SIZE / 2, SIZE / 2, SIZE, SIZE, np.eye(4, dtype=np.float32), seed=seed + i)
            for i in range(batch)
        ]
        self.states = [policy.new_state([s]) for s in specs]
        self.rng = np.random.default_rng(seed)
        # a table seen from 0.3 m, tilted: smooth as a real depth frame is (noise would scatter every patch's
        # points over many voxels and fill the world memory as no camera does)
        rows = np.arange(SIZE, dtype=np.float32)[:, None]
        self.plane = np.repeat(0.3 + 0.001 * rows, SIZE, axis=1).astype(np.float32)
        self.t = 0

    def _obs(self) -> list[Observation]:
        out = []
        for _ in self.states:
            pose = np.eye(4)
            pose[:3, 3] = [0.45, 0.0, 0.3]
            pose[:3, :3] = np.diag([1.0, -1.0, -1.0])
            depth = self.plane if self.depth else None
            rgb = self.rng.integers(0, 256, (SIZE, SIZE, 3), dtype=np.uint8)
            out.append(Observation(rgb=rgb, ee_pose=pose, gripper=0.0, step=self.t, depth=depth))
        return out

    def step(self, sample: bool) -> float:
        """One batched step of every episode; its wall time in ms."""
        obs = self._obs()
        t0 = time.perf_counter()
        out = self.policy.step(PolicyState.stack(self.states), obs, sample=sample)
        self.states = out.state.unstack()
        ms = (time.perf_counter() - t0) * 1e3
        self.t += 1
        return ms


def load(args: argparse.Namespace) -> AtlasPolicy:
    policy = AtlasPolicy.from_checkpoint(args.checkpoint)
    if args.runtime == "onnx":
        from atlasvla.model.onnx_runtime import attach_onnx

        if not args.onnx:
            raise SystemExit("--runtime onnx needs --onnx DIR (an export of the checkpoint, made there if missing)")
        policy = attach_onnx(policy, args.onnx, threads=1, export_if_missing=True)
    return policy


def measure(policy: AtlasPolicy, batch: int, args: argparse.Namespace) -> dict[str, Any]:
    eps = Episodes(policy, batch, args.depth)
    for i in range(args.warmup_steps):  # the memories filled as a running episode's are
        eps.step(i % args.execute_steps == 0)
    memory, full = [], []
    for _ in range(args.repeats):
        memory.append(eps.step(False))
        full.append(eps.step(True))
    m, f = float(np.median(memory)), float(np.median(full))
    per_ep_m, per_ep_f = m / batch, f / batch
    n = args.execute_steps
    core_s = args.hz * (per_ep_f + (n - 1) * per_ep_m) / n / 1e3  # core-seconds per robot-second
    return {
        "batch": batch,
        "memory_only_ms": m,
        "full_ms": f,
        "memory_only_ms_per_episode": per_ep_m,
        "full_ms_per_episode": per_ep_f,
        "core_seconds_per_robot_second": core_s,
        "robots_per_core_at_full_load": 1.0 / core_s,
        "robots_at_full_load": args.cores / core_s,
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--checkpoint", default=str(DEFAULT_CHECKPOINT), help="default: the bundled one")
    ap.add_argument("--runtime", default="onnx", choices=["onnx", "torch"])
    ap.add_argument("--onnx", default=None, help="ONNX export folder of the checkpoint (--runtime onnx)")
    ap.add_argument("--batch", type=int, nargs="+", default=[1, 2, 4, 8, 16])
    ap.add_argument("--repeats", type=int, default=15)
    ap.add_argument("--warmup-steps", type=int, default=24, help="steps of every episode before timing")
    ap.add_argument("--depth", action="store_true", help="send sensor depth with every frame")
    ap.add_argument("--hz", type=float, default=10.0)
    ap.add_argument("--execute-steps", type=int, default=8, help="a chunk every this many steps (the issue's 8)")
    ap.add_argument("--cores", type=int, default=os.cpu_count() or 1, help="cores of the bound (default: all)")
    ap.add_argument("--json", default=None, help="also write the JSON here")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    policy = load(args)
    roof_start = gemm_roof(1)["wall"]
    rows = [measure(policy, b, args) for b in args.batch]
    roof_end = gemm_roof(1)["wall"]
    best = max(rows, key=lambda r: r["robots_at_full_load"])
    result = {
        "benchmark": "capacity",
        "checkpoint": args.checkpoint,
        "runtime": args.runtime,
        "precision": describe(policy)["precision"],
        "depth": bool(args.depth),
        "frame": f"raw {SIZE}x{SIZE} RGB" + (" + depth" if args.depth else ""),
        "hz": args.hz,
        "execute_steps": args.execute_steps,
        "cores": args.cores,
        "threads_per_worker": 1,
        "repeats": args.repeats,
        "rows": rows,
        "robots_at_full_load_best": best["robots_at_full_load"],
        "best_batch": best["batch"],
        "gemm_roof_gflops_start": roof_start,
        "gemm_roof_gflops_end": roof_end,
        "cpu_count": os.cpu_count(),
        "load_avg": list(os.getloadavg()),
        "python": platform.python_version(),
        "torch": torch.__version__,
    }
    print(
        f"{args.runtime} ({result['precision']}), {result['frame']}, "
        f"a chunk every {args.execute_steps} steps at {args.hz:g} Hz:"
    )
    print("| batch | memory-only ms (per episode) | full ms (per episode) | robots per core | robots on", end="")
    print(f" {args.cores} cores |")
    print("| --- | --- | --- | --- | --- |")
    for r in rows:
        print(
            f"| {r['batch']} | {r['memory_only_ms']:.1f} ({r['memory_only_ms_per_episode']:.1f}) | "
            f"{r['full_ms']:.1f} ({r['full_ms_per_episode']:.1f}) | {r['robots_per_core_at_full_load']:.1f} | "
            f"{r['robots_at_full_load']:.1f} |"
        )
    print(f"one-thread fp32 1024^3 matmul: {roof_start:.0f} GFLOP/s before, {roof_end:.0f} after")
    emit_json(result, args.json)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
