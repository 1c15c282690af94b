"""Episode snapshot benchmark (``--state-dir``): bytes per episode, write and restore time.

    python benchmarks/bench_snapshot.py                       # tiny preset, empty memory and after 50 steps
    python benchmarks/bench_snapshot.py --steps 50 --repeats 30 --json out/bench_snapshot.json

For each memory state, one episode's snapshot is written ``--repeats`` times into a temporary state directory
with the server's own code (``atlasvla.server.snapshots``: safetensors + JSON manifest, sha256, fsync, atomic
rename) and read back the way a starting server does (read, checksum, parse, rebuild the ``PolicyState`` on a
fresh state of the same spec). Restored states are checked to equal the written ones tensor for tensor.

Prints a table and a JSON document (also written to ``--json`` if given). Times are per episode, milliseconds;
the write time is what the snapshot thread spends, not time on the event loop.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, Optional

import numpy as np
import torch

from atlasvla.model.policy import AtlasPolicy, EpisodeSpec, Observation, PolicyState
from atlasvla.server.episode_store import LiveEpisode
from atlasvla.server.snapshots import capture, flatten_tensors, read_snapshot, rebuild_state, write_snapshot
from atlasvla_client._proto import policy_pb2
from atlasvla_client.latency import latency_summary

H, W = 224, 224


def make_spec(seed: int) -> EpisodeSpec:
    h2c = np.eye(4)
    h2c[:3, 3] = [0.0, 0.05, 0.04]
    return EpisodeSpec("put the red cube in the bowl", 200.0, 200.0, W / 2, H / 2, W, H, h2c, seed=seed)


def observation(rng: np.random.Generator, t: int) -> Observation:
    pose = np.eye(4)
    pose[:3, 3] = [0.4 + 0.002 * t, 0.0, 0.3]
    pose = pose @ np.diag([1.0, -1.0, -1.0, 1.0])
    return Observation(
        rgb=rng.integers(0, 256, (H, W, 3), dtype=np.uint8),
        ee_pose=pose,
        gripper=0.0,
        step=t,
        depth=(0.3 + 0.4 * rng.random((H, W))).astype(np.float32),
    )


def episode_after(policy: AtlasPolicy, steps: int, seed: int = 0) -> LiveEpisode:
    """A live episode as the server holds it, after ``steps`` full steps (actions and a last response)."""
    spec = make_spec(seed)
    state = policy.new_state([spec])
    rng = np.random.default_rng(seed)
    ep = LiveEpisode(
        episode_id=f"ep_bench{steps}",
        owner="robot-bench",
        robot_id="robot-bench",
        spec=spec,
        state=state,
        created=time.monotonic(),
        last_seen=time.monotonic(),
        world_capacity=int(policy.config.world_capacity),
    )
    for t in range(steps):
        out = policy.step(ep.state, [observation(rng, t)])
        resp = policy_pb2.StepResponse(episode_id=ep.episode_id, step_index=t)
        for i, row in enumerate(out.actions[0].tolist()):
            a = resp.actions.add()
            a.step_index = t + i
            a.values.extend(row)
        ep.state = out.state
        ep.next_step = t + 1
        ep.last_response = resp
        ep.world_tokens = int(out.world_tokens[0])
        ep.latencies_ms.append(out.model_ms + out.preprocess_ms)
    return ep


def same_state(a: PolicyState, b: PolicyState) -> bool:
    fa, fb = flatten_tensors(a), flatten_tensors(b)
    return fa.keys() == fb.keys() and all(torch.equal(fa[k], fb[k]) for k in fa)


def measure(policy: AtlasPolicy, ep: LiveEpisode, repeats: int, directory: Path) -> dict[str, Any]:
    ckpt = str(policy.checkpoint_id)
    snap = capture(ep, time.monotonic())
    write_ms, restore_ms = [], []
    size = 0
    restored: Optional[PolicyState] = None
    for _ in range(repeats):
        t0 = time.perf_counter()
        size = write_snapshot(directory, snap, ckpt)
        write_ms.append((time.perf_counter() - t0) * 1e3)
        t0 = time.perf_counter()
        loaded = read_snapshot(directory / f"{ep.episode_id}.json", ckpt)
        with torch.no_grad():
            restored = rebuild_state(policy.new_state([loaded.spec]), loaded.state_tensors)
        restore_ms.append((time.perf_counter() - t0) * 1e3)
    assert restored is not None and same_state(restored, ep.state), "restored state differs"
    tensors = sum(f.stat().st_size for f in directory.glob(f"{ep.episode_id}.*.safetensors"))
    manifest = (directory / f"{ep.episode_id}.json").stat().st_size
    return {
        "steps": ep.next_step,
        "world_tokens": ep.world_tokens,
        "snapshot_bytes": size,
        "tensors_bytes": tensors,
        "manifest_bytes": manifest,
        "write_ms": latency_summary(write_ms),
        "restore_ms": latency_summary(restore_ms),
    }


def main(argv: Optional[list[str]] = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--preset", default="tiny")
    ap.add_argument("--steps", type=int, default=50, help="steps before the second measurement")
    ap.add_argument("--repeats", type=int, default=30)
    ap.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    ap.add_argument(
        "--dir", default=None, help="write in a temporary folder inside this one (made if missing; default: /tmp)"
    )
    ap.add_argument("--json", default=None, help="also write the JSON document here")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    policy = AtlasPolicy.from_preset(args.preset, seed=0)
    rows = {}
    if args.dir is not None:  # e.g. the disk a server's --state-dir will be on
        Path(args.dir).mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=args.dir) as tmp:
        for label, steps in (("empty memory", 0), (f"after {args.steps} steps", args.steps)):
            print(f"{label}: stepping and measuring ...", file=sys.stderr, flush=True)
            rows[label] = measure(policy, episode_after(policy, steps), args.repeats, Path(tmp))
    doc = {
        "benchmark": "bench_snapshot",
        "preset": args.preset,
        "checkpoint_id": str(policy.checkpoint_id),
        "repeats": args.repeats,
        "threads": args.threads,
        "machine": {"platform": platform.platform(), "cpus": os.cpu_count(), "python": platform.python_version()},
        "results": rows,
    }
    print()
    print(f"{'episode snapshot (' + args.preset + ')':<24}{'bytes':>12}{'write p50 ms':>14}{'restore p50 ms':>16}")
    for label, r in rows.items():
        print(
            f"{label:<24}{r['snapshot_bytes']:>12,}{r['write_ms']['p50_ms']:>14.2f}{r['restore_ms']['p50_ms']:>16.2f}"
        )
    print()
    text = json.dumps(doc, indent=2)
    print(text)
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(text + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
