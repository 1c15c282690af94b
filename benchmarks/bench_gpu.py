"""GPU check: the `paper` preset (8.9 B parameters, random weights) stepping in bf16 on one GPU.

    benchmarks/gpu_check.sh [ARGS]        # the one command for a GPU host (paper, bf16, cuda, B = 1 and 8)
    python benchmarks/bench_gpu.py --dry-run [--dtype float32]   # the same code path on the CPU, `tiny`, seconds

For B episodes stepping together (--batch) and each variant of the DDIM loop (--variants) it measures
- step latency (p50, p90, p99, mean, max) of `AtlasPolicy.step`: preprocessing, vision, memory updates,
  backbone, retrieval and the DDIM loop (ddim_steps, classifier-free guidance), each step a new observation
  of a running episode; the first --warmup-steps steps (warm-up, compilation, CUDA-graph recording) are not
  counted;
- peak GPU memory (torch.cuda.max_memory_allocated) of each case, and the weights' share;
- time per part: vision, depth, memory update (world + ego), backbone, retrieval (ego + world) and the DiT
  loop (`AtlasVLA.sample`), "other" is the rest of the step; measured in separate repeats with a device
  synchronisation around each part, so the parts add up to a slightly slower step than the plain one;
- variants of the DDIM loop: `eager`, and `compiled`: `atlasvla serve --compile`'s `AtlasPolicy.compile`, the
  denoiser call of each DDIM step under torch.compile (CUDA graphs on CUDA), with its compile time (first step
  minus a timed step) and its largest action difference from `eager` at the same step (the memories do not
  depend on the actions, so both variants see the same states). Every eager case runs before the first
  compiled one.

The policy is the one `atlasvla serve` builds (`AtlasPolicy.from_config` / `from_preset` with `--openvla DIR`,
`--precision`): in bfloat16 one copy of the compute modules' weights in bfloat16, camera geometry,
back-projection and both memories in float32 (docs/model.md, "Precision"); no patches.

The JSON (printed, and written to --json after every case, so an interrupted run keeps what it measured)
has one row per (variant, batch); the target of issue 16 is <= 40 ms per step for one episode on one H100.
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import json
import os
import platform
import resource
import sys
import time
import traceback
from collections import defaultdict
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import numpy as np  # noqa: E402
import torch  # noqa: E402

import atlasvla.model.network as network_module  # noqa: E402
from atlasvla.model.config import AtlasConfig, get_preset  # noqa: E402
from atlasvla.model.info import count_parameters  # noqa: E402
from atlasvla.model.network import AtlasVLA  # noqa: E402
from atlasvla.model.policy import AtlasPolicy, EpisodeSpec, Observation, PolicyState, StepOutput  # noqa: E402
from atlasvla_client.latency import latency_summary  # noqa: E402

TARGET_STEP_MS_1EP = 40.0
DTYPES = {"bfloat16": torch.bfloat16, "float32": torch.float32}
PARTS = ("vision", "depth", "keypoints", "memory", "backbone", "retrieval", "dit")
# part -> attributes of the AtlasVLA instance (modules, or the method `sample`)
MODULE_PARTS = {
    "vision": ("vision",),
    "depth": ("depth_head", "depth_estimator"),
    "keypoints": ("keypoints",),
    "backbone": ("backbone",),
    "retrieval": ("ego_retrieval", "world_retrieval"),
    "dit": ("sample",),
}
# part -> functions of the network module that `AtlasVLA.observe` calls by name
FUNCTION_PARTS = {
    "depth": ("sensor_confidence", "patch_depth"),
    "memory": ("update_world_memory", "consolidate"),
}


# ---- building -------------------------------------------------------------------------------------------
def meta_parameters(cfg: AtlasConfig) -> dict[str, int]:
    """Parameter counts per module group of `cfg`'s network, built on the meta device (no weights allocated)."""
    with torch.device("meta"):
        model = AtlasVLA(cfg)
    return count_parameters(model)


def build_policy(
    cfg: AtlasConfig, device: torch.device, dtype: torch.dtype, seed: int = 0, openvla: str = ""
) -> AtlasPolicy:
    """The policy `atlasvla serve` builds for these settings: `cfg`'s network on `device` in `dtype`, OpenVLA's
    weights from `openvla` when given, the rest from `seed`."""
    precision = next(k for k, v in DTYPES.items() if v == dtype)
    if openvla:
        return AtlasPolicy.from_preset(
            cfg.preset, seed=seed, device=str(device), precision=precision, openvla_weights=openvla
        )
    return AtlasPolicy.from_config(cfg, seed=seed, device=str(device), precision=precision)


def _dynamo_counts() -> dict[str, int]:
    """Graphs torch.compile has captured and graph breaks it has taken so far in this process."""
    from torch._dynamo.utils import counters

    return {"graphs": int(counters["stats"]["unique_graphs"]), "graph_breaks": sum(counters["graph_break"].values())}


# ---- per-part timing ------------------------------------------------------------------------------------
def synchronize(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


class PartTimer:
    """Wall time of the parts of a step (MODULE_PARTS, FUNCTION_PARTS), each synchronised on the device,
    while `installed()` is active. Nested parts (a part called inside another) count once, in the outer one."""

    def __init__(self, model: AtlasVLA, device: torch.device) -> None:
        self.model, self.device = model, device
        self.ms: dict[str, float] = defaultdict(float)
        self._depth = 0

    def _wrap(self, part: str, fn: Callable[..., Any]) -> Callable[..., Any]:
        @functools.wraps(fn)
        def timed(*args: Any, **kwargs: Any) -> Any:
            if self._depth:
                return fn(*args, **kwargs)
            synchronize(self.device)
            t0 = time.perf_counter()
            self._depth += 1
            try:
                out = fn(*args, **kwargs)
                synchronize(self.device)
            finally:
                self._depth -= 1
            self.ms[part] += (time.perf_counter() - t0) * 1e3
            return out

        return timed

    @contextlib.contextmanager
    def installed(self) -> Iterator[PartTimer]:
        model = self.model
        with contextlib.ExitStack() as stack:
            for part, names in MODULE_PARTS.items():
                for name in names:
                    obj = getattr(model, name, None)
                    if obj is None:
                        continue
                    if isinstance(obj, torch.nn.Module):
                        obj.forward = self._wrap(part, obj.forward)
                        stack.callback(delattr, obj, "forward")
                    else:  # a bound method: shadowed on the instance
                        object.__setattr__(model, name, self._wrap(part, obj))
                        stack.callback(object.__delattr__, model, name)
            for part, names in FUNCTION_PARTS.items():
                for name in names:
                    fn = getattr(network_module, name)
                    setattr(network_module, name, self._wrap(part, fn))
                    stack.callback(setattr, network_module, name, fn)
            yield self


# ---- episodes ---------------------------------------------------------------------------------------------
class Episodes:
    """B episodes of random frames at `size` pixels (with sensor depth unless no_depth) and a moving hand."""

    POOL = 16  # distinct frames, reused across steps and episodes

    def __init__(self, batch: int, size: int, no_depth: bool, seed: int = 0) -> None:
        rng = np.random.default_rng(seed)
        self.batch, self.size = batch, size
        self.rgb = rng.integers(0, 256, (self.POOL, size, size, 3), dtype=np.uint8)
        self.depth = None if no_depth else rng.uniform(0.2, 0.5, (self.POOL, size, size)).astype(np.float32)

    def specs(self) -> list[EpisodeSpec]:
        s = self.size
        f = (s / 2) / np.tan(np.radians(30))
        h2e = np.eye(4)
        h2e[:3, 3] = [0.06, 0.0, -0.08]
        return [
            EpisodeSpec("put the red cube in the tray", f, f, s / 2, s / 2, s, s, h2e, i) for i in range(self.batch)
        ]

    def observations(self, t: int) -> list[Observation]:
        pose = np.eye(4)
        pose[:3, :3] = np.diag([1.0, -1.0, -1.0])
        pose[:3, 3] = [0.4 + 0.005 * t, 0.1 * np.sin(t / 10), 0.3]
        out = []
        for i in range(self.batch):
            k = (i + t) % self.POOL
            depth = None if self.depth is None else self.depth[k]
            out.append(Observation(self.rgb[k], pose, float(t % 2), t, depth))
        return out


# ---- one case -----------------------------------------------------------------------------------------------
def _step(policy: AtlasPolicy, state: PolicyState, obs: list[Observation]) -> tuple[StepOutput, float]:
    synchronize(policy.device)
    t0 = time.perf_counter()
    out = policy.step(state, obs)
    synchronize(policy.device)
    return out, (time.perf_counter() - t0) * 1e3


def run_case(
    policy: AtlasPolicy,
    variant: str,
    batch: int,
    a: argparse.Namespace,
    eager_actions: dict[int, np.ndarray],
) -> dict[str, Any]:
    """Warm-up, timed steps and per-part steps of one (variant, batch) on a fresh batch of episodes."""
    device, model = policy.device, policy.model
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)
    episodes = Episodes(batch, a.image_size, a.no_depth)
    row: dict[str, Any] = {"variant": variant, "batch": batch}
    graphs_before = _dynamo_counts()
    with contextlib.ExitStack() as stack:
        stack.enter_context(torch.inference_mode())
        if variant == "compiled":
            row["compiled"] = "denoise"
            row["compile_backend"] = a.compile_backend
            row["compile_mode"] = a.compile_mode if a.compile_backend == "inductor" else None
        state = policy.new_state(episodes.specs())
        t = 0
        warmup_ms = []
        t0 = time.perf_counter()
        for _ in range(a.warmup_steps):
            out, ms = _step(policy, state, episodes.observations(t))
            state, t = out.state, t + 1
            warmup_ms.append(ms)
        row["warmup_s"] = time.perf_counter() - t0
        step_ms, model_ms, pre_ms = [], [], []
        first_actions = None
        finite = True
        for _ in range(a.repeats):
            out, ms = _step(policy, state, episodes.observations(t))
            finite = finite and bool(np.isfinite(out.actions).all())
            if first_actions is None:
                first_actions = out.actions
                row["world_tokens_at_start"] = [int(n) for n in out.world_tokens]
            state, t = out.state, t + 1
            step_ms.append(ms)
            model_ms.append(out.model_ms)
            pre_ms.append(out.preprocess_ms)
        row["world_tokens_at_end"] = [int(n) for n in out.world_tokens]
        timer = PartTimer(model, device)
        part_ms: dict[str, list[float]] = defaultdict(list)
        with timer.installed():
            for _ in range(a.part_repeats):
                timer.ms.clear()
                out, ms = _step(policy, state, episodes.observations(t))
                state, t = out.state, t + 1
                parts = dict(timer.ms)
                parts["preprocess"] = out.preprocess_ms
                for p in (*PARTS, "preprocess"):
                    part_ms[p].append(parts.get(p, 0.0))
                part_ms["other"].append(ms - sum(parts.values()))
                part_ms["step"].append(ms)
    if variant == "compiled":
        row["dynamo"] = {k: v - graphs_before[k] for k, v in _dynamo_counts().items()}
    summary = latency_summary(step_ms)
    row.update(
        step_ms=summary,
        step_ms_p50=summary["p50_ms"],
        step_ms_p90=summary["p90_ms"],
        step_ms_per_episode=summary["p50_ms"] / batch,
        model_ms_p50=float(np.median(model_ms)),
        preprocess_ms_p50=float(np.median(pre_ms)),
        first_step_s=warmup_ms[0] / 1e3 if warmup_ms else None,
        parts_ms={p: float(np.median(v)) for p, v in part_ms.items()},
        actions_finite=finite,
    )
    if variant == "compiled" and warmup_ms:
        row["compile_s"] = max(0.0, (warmup_ms[0] - summary["p50_ms"]) / 1e3)
    if first_actions is not None:  # always set: repeats >= 1
        if variant == "eager":
            eager_actions[batch] = first_actions
        elif batch in eager_actions:
            ref = eager_actions[batch]
            row["max_abs_pose_action_diff_vs_eager"] = float(np.abs(first_actions[..., :6] - ref[..., :6]).max())
            row["gripper_agreement_vs_eager"] = float((first_actions[..., 6] == ref[..., 6]).mean())
    if device.type == "cuda":
        row["peak_gpu_memory_gib"] = torch.cuda.max_memory_allocated(device) / 2**30
    return row


# ---- report ------------------------------------------------------------------------------------------------
def device_info(device: torch.device) -> dict[str, Any]:
    info: dict[str, Any] = {"type": device.type, "torch": torch.__version__, "python": platform.python_version()}
    if device.type == "cuda":
        p = torch.cuda.get_device_properties(device)
        info.update(name=p.name, capability=f"{p.major}.{p.minor}", memory_gib=p.total_memory / 2**30)
        info["cuda"] = torch.version.cuda
    else:
        info.update(name=platform.processor() or platform.machine(), threads=torch.get_num_threads())
    return info


def print_table(result: dict[str, Any]) -> None:
    cols = (*PARTS, "preprocess", "other")
    print(
        f"{'variant':>9} {'B':>2} {'p50 ms':>8} {'p90 ms':>8} {'ms/ep':>7} {'peak GiB':>8} {'compile s':>9}  "
        + " ".join(f"{c:>9}" for c in cols)
    )
    for r in result["rows"]:
        if "error" in r:
            print(f"{r['variant']:>9} {r['batch']:>2}  error: {r['error']}")
            continue
        peak = r.get("peak_gpu_memory_gib")
        comp = r.get("compile_s")
        print(
            f"{r['variant']:>9} {r['batch']:>2} {r['step_ms_p50']:>8.1f} {r['step_ms_p90']:>8.1f} "
            f"{r['step_ms_per_episode']:>7.1f} {'-' if peak is None else f'{peak:.2f}':>8} "
            f"{'-' if comp is None else f'{comp:.1f}':>9}  "
            + " ".join(f"{r['parts_ms'].get(c, 0.0):>9.2f}" for c in cols)
        )
    print("parts: median ms of each part in separate, synchronised steps; other = step - parts")
    t = result["target"]
    best = t["best_step_ms_1ep"]
    verdict = "n/a" if best is None else ("met" if t["met"] else "not met")
    print(
        f"target: <= {t['step_ms_1ep']:.0f} ms per step, 1 episode: best p50 {best} ms ({t['best_variant']}): {verdict}"
    )


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="cuda", help="cuda | cuda:N | cpu")
    ap.add_argument("--preset", default="paper")
    ap.add_argument("--openvla", default="", help="an OpenVLA-7B folder for the paper preset (default: random weights)")
    ap.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE", help="config override (JSON value)")
    ap.add_argument("--dtype", default="bfloat16", choices=sorted(DTYPES))
    ap.add_argument("--batch", type=int, nargs="+", default=[1, 8])
    ap.add_argument("--variants", nargs="+", default=["eager", "compiled"], choices=["eager", "compiled"])
    ap.add_argument("--compile-backend", default="inductor", help="torch.compile backend (eager: tracing only)")
    ap.add_argument(
        "--compile-mode", default=None, help="inductor mode (default: reduce-overhead, CUDA graphs, on CUDA)"
    )
    ap.add_argument("--warmup-steps", type=int, default=10, help="steps of each case before timing")
    ap.add_argument("--repeats", type=int, default=30, help="timed steps per case")
    ap.add_argument("--part-repeats", type=int, default=10, help="steps per case with per-part timing")
    ap.add_argument("--image-size", type=int, default=None, help="frame size sent (default: the model's)")
    ap.add_argument("--no-depth", action="store_true", help="send no sensor depth (the depth head runs)")
    ap.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", default=None, help="also write the JSON here (after every case)")
    ap.add_argument(
        "--dry-run",
        action="store_true",
        help="the same code path on the CPU in seconds: --device cpu --preset tiny --batch 1 2 --warmup-steps 2 "
        "--repeats 3 --part-repeats 2 --compile-backend eager --threads 1 (later flags given explicitly still count)",
    )
    argv = sys.argv[1:] if argv is None else argv
    if "--dry-run" in argv:
        dry = ["--device", "cpu", "--preset", "tiny", "--batch", "1", "2", "--warmup-steps", "2", "--repeats", "3"]
        dry += ["--part-repeats", "2", "--compile-backend", "eager", "--threads", "1"]
        argv = dry + argv
    a = ap.parse_args(argv)
    if a.repeats < 1 or a.warmup_steps < 0 or a.part_repeats < 1 or min(a.batch) < 1:
        ap.error("need --repeats >= 1, --part-repeats >= 1, --warmup-steps >= 0 and every --batch >= 1")
    if a.threads:
        torch.set_num_threads(a.threads)
    device = torch.device(a.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        print(f"no CUDA device visible to torch {torch.__version__}; use --device cpu or --dry-run", file=sys.stderr)
        return 2
    overrides = {}
    for item in a.set:
        key, _, value = item.partition("=")
        try:
            overrides[key] = json.loads(value)
        except json.JSONDecodeError:
            overrides[key] = value
    cfg = get_preset(a.preset, **overrides)
    if cfg.tokenizer == "llama" and not cfg.openvla_weights and "tokenizer" not in overrides:
        # random weights have no tokenizer folder: byte ids (the same number of text tokens per step is what counts)
        cfg = cfg.replace(tokenizer="bytes")
    a.image_size = a.image_size or cfg.image_size
    dtype = DTYPES[a.dtype]

    result: dict[str, Any] = {
        "preset": cfg.preset,
        "overrides": overrides,
        "dtype": a.dtype,
        "device": device_info(device),
        "ddim_steps": cfg.ddim_steps,
        "cfg_scale": cfg.cfg_scale,
        "chunk_len": cfg.chunk_len,
        "world_capacity": cfg.world_capacity,
        "tokens_per_frame": cfg.tokens_per_frame,
        "image_size": a.image_size,
        "sensor_depth": not a.no_depth,
        "warmup_steps": a.warmup_steps,
        "repeats": a.repeats,
        "part_repeats": a.part_repeats,
        "meta_parameters": meta_parameters(cfg),
    }
    t0 = time.perf_counter()
    policy = build_policy(cfg, device, dtype, a.seed, a.openvla)
    synchronize(device)
    result["build_s"] = time.perf_counter() - t0
    params = list(policy.model.parameters())
    result["parameters"] = count_parameters(policy.model)
    result["parameter_dtypes"] = sorted({str(p.dtype).removeprefix("torch.") for p in params})
    result["weights_gib"] = sum(p.numel() * p.element_size() for p in params) / 2**30
    if device.type == "cuda":
        result["gpu_memory_after_build_gib"] = torch.cuda.memory_allocated(device) / 2**30
    result["rows"] = []
    result["target"] = {"step_ms_1ep": TARGET_STEP_MS_1EP, "best_step_ms_1ep": None, "best_variant": None, "met": None}

    failed = False
    eager_actions: dict[int, np.ndarray] = {}
    for variant in sorted(a.variants, key=["eager", "compiled"].index):  # compiling is for good: eager first
        if variant == "compiled":
            policy.compile(a.compile_mode if a.compile_backend == "inductor" else None, backend=a.compile_backend)
        for batch in a.batch:
            try:
                row = run_case(policy, variant, batch, a, eager_actions)
            except Exception as e:  # reported in the row and on stderr; the exit status says it failed
                traceback.print_exc()
                failed = True
                row = {"variant": variant, "batch": batch, "error": f"{type(e).__name__}: {e}"}
                if device.type == "cuda":
                    torch.cuda.empty_cache()
            result["rows"].append(row)
            if batch == 1 and "step_ms_p50" in row:
                best = result["target"]["best_step_ms_1ep"]
                if best is None or row["step_ms_p50"] < best:
                    result["target"].update(best_step_ms_1ep=round(row["step_ms_p50"], 2), best_variant=variant)
                    result["target"]["met"] = row["step_ms_p50"] <= TARGET_STEP_MS_1EP
            if device.type == "cuda":
                result["peak_gpu_memory_gib"] = max(r.get("peak_gpu_memory_gib", 0.0) for r in result["rows"])
            result["peak_host_rss_gib"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20
            if a.json:
                Path(a.json).parent.mkdir(parents=True, exist_ok=True)
                Path(a.json).write_text(json.dumps(result, indent=2))
    print_table(result)
    print(json.dumps(result))
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
