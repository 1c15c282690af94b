"""Model benchmark (tiny preset, this machine): one policy step for 1 and 8 episodes, the world-memory
update at full capacity, and parameter counts. Prints a table and JSON (--json FILE to save).

    python benchmarks/bench_model.py [--threads 1 2] [--repeats 30] [--checkpoint model/checkpoints/tiny-pick-place]

Without --checkpoint it times the `tiny` preset; with it, that checkpoint's own config.

Targets: world-memory update at capacity <= 5% of a tiny step; a tiny step for one episode
<= 60 ms on 2 cores with 10 DDIM steps and CFG.
"""

from __future__ import annotations

import argparse
import json
import os
import time

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import numpy as np  # noqa: E402
import torch  # noqa: E402
from _common import model_obs, model_spec  # noqa: E402  (benchmarks/ is on sys.path when run as a script)

from atlasvla.model.info import count_parameters  # noqa: E402
from atlasvla.model.policy import AtlasPolicy  # noqa: E402
from atlasvla.model.world_memory import empty_world_memory, update_world_memory  # noqa: E402
from atlasvla_client.latency import latency_summary  # noqa: E402


def bench_step(policy, B, repeats, size):
    rng = np.random.default_rng(0)
    state = policy.new_state([model_spec(i, size) for i in range(B)])
    times = []
    for t in range(repeats + 5):
        obs = [model_obs(rng, t, size) for _ in range(B)]
        t0 = time.perf_counter()
        out = policy.step(state, obs)
        dt = time.perf_counter() - t0
        state = out.state
        if t >= 5:
            times.append(dt * 1e3)
    return latency_summary(times)["p50_ms"]


def bench_world_update(cfg, B, repeats):
    g = torch.Generator().manual_seed(0)
    P, D, C = cfg.tokens_per_frame, cfg.d_model, cfg.world_capacity
    mem = empty_world_memory(B, C, D)
    t = 0
    while int(mem.num_tokens().min()) < C:  # fill to capacity with new voxels
        pts = torch.rand(B, P, 3, generator=g) * 3.0
        mem = update_world_memory(
            mem,
            torch.randn(B, P, D, generator=g),
            pts,
            torch.ones(B, P),
            torch.full((B,), t),
            voxel_size=cfg.voxel_size,
            decay=cfg.world_decay,
            window=10**6,
        )
        t += 1
    times = []
    for i in range(repeats):
        pts = torch.rand(B, P, 3, generator=g) * 3.0
        feats = torch.randn(B, P, D, generator=g)
        t0 = time.perf_counter()
        mem = update_world_memory(
            mem,
            feats,
            pts,
            torch.ones(B, P),
            torch.full((B,), t + i),
            voxel_size=cfg.voxel_size,
            decay=cfg.world_decay,
            window=10**6,
        )
        times.append((time.perf_counter() - t0) * 1e3)
    assert int(mem.num_tokens().max()) <= C
    return latency_summary(times)["p50_ms"]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--repeats", type=int, default=30)
    ap.add_argument("--image-size", type=int, default=128, help="frame size sent to the policy")
    ap.add_argument("--checkpoint", default=None, help="time this checkpoint's config instead of the tiny preset")
    ap.add_argument("--json", default=None)
    a = ap.parse_args()
    policy = AtlasPolicy.from_checkpoint(a.checkpoint) if a.checkpoint else AtlasPolicy.from_preset("tiny")
    cfg = policy.config
    rows = []
    for th in a.threads:
        torch.set_num_threads(th)
        with torch.no_grad():
            s1 = bench_step(policy, 1, a.repeats, a.image_size)
            s8 = bench_step(policy, 8, a.repeats, a.image_size)
            w1 = bench_world_update(cfg, 1, a.repeats)
            w8 = bench_world_update(cfg, 8, a.repeats)
        rows.append(
            {
                "threads": th,
                "step_ms_1ep": s1,
                "step_ms_8ep": s8,
                "step_ms_per_ep_at_8": s8 / 8,
                "world_update_full_ms_1ep": w1,
                "world_update_full_ms_8ep": w8,
                "world_update_share_1ep": w1 / s1,
                "world_update_share_8ep": w8 / s8,
            }
        )
    result = {
        "preset": cfg.preset,
        "checkpoint": a.checkpoint,
        "keypoints": cfg.keypoints,
        "subgoal_cond": cfg.subgoal_cond,
        "ddim_steps": cfg.ddim_steps,
        "cfg_scale": cfg.cfg_scale,
        "world_capacity": cfg.world_capacity,
        "tokens_per_frame": cfg.tokens_per_frame,
        "parameters": count_parameters(policy.model),
        "rows": rows,
        "targets": {"step_ms_1ep": 60.0, "world_update_share": 0.05},
    }
    print(
        f"{'threads':>7} {'step 1 ep':>10} {'step 8 ep':>10} {'per ep @8':>10} "
        f"{'world@cap 1':>12} {'world@cap 8':>12} {'share 1':>8} {'share 8':>8}"
    )
    for r in rows:
        print(
            f"{r['threads']:>7} {r['step_ms_1ep']:>8.1f}ms {r['step_ms_8ep']:>8.1f}ms "
            f"{r['step_ms_per_ep_at_8']:>8.1f}ms "
            f"{r['world_update_full_ms_1ep']:>10.2f}ms {r['world_update_full_ms_8ep']:>10.2f}ms "
            f"{r['world_update_share_1ep'] * 100:>7.1f}% {r['world_update_share_8ep'] * 100:>7.1f}%"
        )
    print("parameters:", ", ".join(f"{k} {v / 1e6:.2f}M" for k, v in result["parameters"].items()))
    print(json.dumps(result))
    if a.json:
        with open(a.json, "w") as f:
            json.dump(result, f, indent=2)


if __name__ == "__main__":
    main()
