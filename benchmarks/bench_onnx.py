"""Torch vs ONNX Runtime for the per-step parts, in one run: each exported part (vision encoder, backbone,
ego and world retrieval, one denoiser call), `perception` (everything before the memories: one graph when
every episode sent depth), the observation step without the DiT (`observe`), the DDIM loop (`dit_loop`: 10
denoiser calls with CFG) and a whole policy step, for 1 and 8 episodes.

    python benchmarks/bench_onnx.py [--threads 1] [--repeats 30] [--episodes 1 8] [--json FILE]

Each part gets the inputs it sees at step `--warmup-steps` of a synthetic episode (world memory filled by
the steps before), on the bundled checkpoint. Torch and ORT calls alternate within each repeat, so both
see the same machine load; the table shows medians, the JSON the full latency summaries.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from collections.abc import Callable
from typing import Any

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import numpy as np  # noqa: E402
import torch  # noqa: E402
from _common import model_obs, model_spec  # noqa: E402  (benchmarks/ is on sys.path when run as a script)

from atlasvla.model.onnx_export import export_onnx  # noqa: E402
from atlasvla.model.onnx_runtime import ONNX_PARTS, attach_onnx  # noqa: E402
from atlasvla.model.policy import AtlasPolicy, noise_for, preprocess  # noqa: E402
from atlasvla_client.latency import latency_summary  # noqa: E402

PARTS = ("vision", "backbone", "ego_retrieval", "world_retrieval", "denoiser")  # the sampler is `dit_loop`


def _capture(policy: AtlasPolicy, run: Callable[[], Any]) -> dict[str, tuple[Any, ...]]:
    """The positional inputs of each ORT part's first call (through its forward) during `run()`."""
    seen: dict[str, tuple[Any, ...]] = {}
    hooks = []
    for name in PARTS:

        def hook(_m: torch.nn.Module, args: tuple[Any, ...], name: str = name) -> None:
            seen.setdefault(name, args)

        part = getattr(policy.runtime, name, None)  # the OnnxRuntime's stand-in, when the policy attached it
        if part is not None:
            hooks.append(part.register_forward_pre_hook(hook))
    try:
        run()
    finally:
        for h in hooks:
            h.remove()
    return seen


def _time_pair(f_torch: Callable[[], Any], f_onnx: Callable[[], Any], repeats: int) -> dict[str, Any]:
    """Alternating calls, 3 unmeasured first."""
    t_torch, t_onnx = [], []
    for i in range(repeats + 3):
        for f, out in ((f_torch, t_torch), (f_onnx, t_onnx)):
            t0 = time.perf_counter()
            f()
            dt = (time.perf_counter() - t0) * 1e3
            if i >= 3:
                out.append(dt)
    return {"torch": latency_summary(t_torch), "onnx": latency_summary(t_onnx)}


@torch.no_grad()
def bench(
    tp: AtlasPolicy,
    op: AtlasPolicy,
    vp: AtlasPolicy,
    dp: AtlasPolicy,
    B: int,
    repeats: int,
    warmup_steps: int,
    size: int,
    depth: bool,
) -> dict[str, Any]:
    rng = np.random.default_rng(B)
    state = tp.new_state([model_spec(i, size) for i in range(B)])
    for t in range(warmup_steps):
        state = tp.step(state, [model_obs(rng, t, size, depth) for _ in range(B)], sample=False).state
    obs = [model_obs(rng, warmup_steps, size, depth) for _ in range(B)]
    c = tp.config
    batch = preprocess(c, state, obs, tp.device)
    noise = torch.stack([noise_for(int(state.seed[i]), o.step, (c.chunk_len, c.action_dim)) for i, o in enumerate(obs)])
    cond, _, _ = tp.model.observe(state.memory, batch)
    # the ORT policy calls each part through forward (the torch sampler calls the denoiser's pieces instead);
    # the denoiser's inputs come from a policy whose only ORT part is the denoiser (the per-call DDIM loop)
    # (the parts' inputs from a policy without the perception graph, which would bypass vision and backbone)
    inputs = _capture(vp, lambda: vp.model.observe(state.memory, batch, parts=vp.runtime.parts))
    inputs |= _capture(dp, lambda: dp.runtime.parts.sample(cond, noise))
    rows: dict[str, Any] = {}
    for name in PARTS:
        args = inputs[name]
        rows[name] = _time_pair(
            lambda n=name, a=args: getattr(tp.model, n)(*a), lambda n=name, a=args: getattr(op.runtime, n)(*a), repeats
        )
    rows["perception"] = _time_pair(lambda: tp.model.perceive(batch), lambda: op.runtime.perceive(batch), repeats)
    rows["observe"] = _time_pair(
        lambda: tp.model.observe(state.memory, batch),
        lambda: op.model.observe(state.memory, batch, parts=op.runtime.parts),
        repeats,
    )
    rows["dit_loop"] = _time_pair(lambda: tp.model.sample(cond, noise), lambda: op.runtime.sample(cond, noise), repeats)
    rows["step"] = _time_pair(lambda: tp.step(state, obs), lambda: op.step(state, obs), repeats)
    world_tokens = int(state.memory.world.num_tokens().max())
    return {"episodes": B, "world_tokens": world_tokens, "parts": rows}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--threads", type=int, default=1, help="torch threads and ORT intra-op threads")
    ap.add_argument("--repeats", type=int, default=30)
    ap.add_argument("--episodes", type=int, nargs="+", default=[1, 8])
    ap.add_argument("--warmup-steps", type=int, default=20, help="steps that fill the memories before timing")
    ap.add_argument("--image-size", type=int, default=128, help="frame size sent to the policy")
    ap.add_argument("--no-depth", action="store_true", help="send no depth (the learned depth head runs)")
    ap.add_argument("--checkpoint", default=None, help="checkpoint folder (default: the bundled one)")
    ap.add_argument(
        "--onnx-dir", default=None, help="an ONNX export of that checkpoint (default: export to a temp dir)"
    )
    ap.add_argument("--json", default=None)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    tp = AtlasPolicy.from_checkpoint(a.checkpoint) if a.checkpoint else AtlasPolicy.default()
    with tempfile.TemporaryDirectory() as tmp:
        folder = a.onnx_dir or export_onnx(tp, tmp)
        op = attach_onnx(tp, folder, threads=a.threads)
        vp = attach_onnx(tp, folder, threads=a.threads, parts=[p for p in ONNX_PARTS if not p.startswith("perception")])
        dp = attach_onnx(tp, folder, threads=a.threads, parts=("denoiser",))
        runs = [bench(tp, op, vp, dp, B, a.repeats, a.warmup_steps, a.image_size, not a.no_depth) for B in a.episodes]
    import onnxruntime

    result = {
        "checkpoint_id": tp.checkpoint_id,
        "preset": tp.config.preset,
        "threads": a.threads,
        "repeats": a.repeats,
        "depth_sent": not a.no_depth,
        "torch": torch.__version__,
        "onnxruntime": onnxruntime.__version__,
        "runs": runs,
        "faster_step": {
            str(r["episodes"]): min(("torch", "onnx"), key=lambda k: r["parts"]["step"][k]["p50_ms"]) for r in runs
        },
    }
    print(f"threads {a.threads}, {a.repeats} repeats, medians in ms (torch / onnx / ratio)")
    heads = [f"B={r['episodes']} ({r['world_tokens']} world tokens)" for r in runs]
    print(f"{'part':<16}" + "".join(f"{h:>36}" for h in heads))
    for name in list(PARTS) + ["perception", "observe", "dit_loop", "step"]:
        cells = []
        for r in runs:
            t, o = (r["parts"][name][k]["p50_ms"] for k in ("torch", "onnx"))
            cells.append(f"{t:9.2f} / {o:8.2f} / {t / o:5.2f}x")
        print(f"{name:<16}" + "".join(f"{c:>36}" for c in cells))
    print("faster per step:", result["faster_step"])
    print(json.dumps(result))
    if a.json:
        with open(a.json, "w") as f:
            json.dump(result, f, indent=2)


if __name__ == "__main__":
    main()
