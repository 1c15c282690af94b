"""Step efficiency: how close one policy step comes to this CPU's matmul roof, and where its time goes.

    OMP_NUM_THREADS=1 python benchmarks/bench_step.py [--threads 1 2] [--batch 1 8] [--repeats 30]
        [--checkpoint DIR | --preset tiny] [--reference MODEL_DIR] [--onnx DIR [--onnx-reference DIR]]
        [--json FILE]

In one run it measures
- the roof: fp32 1024^3 matmul GFLOP/s at 1 and 2 threads and each --threads (again after each row's steps);
- one `AtlasPolicy.step` (preprocessing, observe, DDIM + CFG) for B episodes, B in --batch: its FLOPs
  (torch.utils.flop_counter: matmuls, convolutions, attention) and its median time over --repeats, so its
  achieved GFLOP/s and the ratio to the roof;
- FLOPs and time per part: preprocess, vision, depth, keypoints, memory update (world + ego), backbone,
  retrieval (ego + world) and the DiT loop; "other" is the rest of the step.

--onnx DIR also times the ONNX Runtime policy (`attach_onnx` over DIR, exported there when it holds no
export) at the same batch, interleaved with the others. Its parts are those the graphs run: preprocess,
perception (vision, depth, keypoints and backbone in one graph), memory update, retrieval and the DiT loop (the
sampler graph). ORT's work is invisible to torch's FLOP counter, so its FLOPs are counted on the torch twin with
the same weights, state and observations (the same work). The roof of ONNX Runtime's own 1024^3 MatMul is
measured too; `roof_ratio_best` divides by the higher of the two roofs. `graphs_cpu_ms` is the CPU time inside
the graphs' run calls alone and `roof_ratio_graphs_only` the ratio the step would reach if the torch and Python
work between them (memory update, preprocessing, conversions) took none: a ceiling for the graphs as exported.
--onnx-reference DIR adds a row for
another export of the same checkpoint (e.g. one made by another commit's exporter), timed interleaved with
--onnx's, and reports the speedup of --onnx's export over it, whole step and per part, and their action difference.

Every repeat steps the same state (the memories after --warmup-steps steps of one episode each) with the same
observations, so each repeat does the same work. --reference DIR loads another copy of the model package
(e.g. `git worktree add /tmp/ref <commit>` and DIR = /tmp/ref/model) with the same weights and times it
interleaved with the current one, repeat by repeat, and checks that both give the same actions.
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import importlib
import importlib.util
import json
import os
import sys
import time
from collections import defaultdict
from collections.abc import Callable, Iterator
from pathlib import Path
from types import ModuleType
from typing import Any

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import numpy as np  # noqa: E402
import torch  # noqa: E402
from _common import gemm_roof, matmul_gflops  # noqa: E402  (benchmarks/ is on sys.path when run as a script)
from torch.utils.flop_counter import FlopCounterMode  # noqa: E402

import atlasvla.model.policy as current_policy  # noqa: E402

PARTS = ("preprocess", "vision", "depth", "keypoints", "memory", "backbone", "retrieval", "dit")
# the parts of a step under ONNX Runtime: `perceive` is one graph (vision, depth, keypoints, backbone)
ORT_PARTS = ("preprocess", "perception", "memory", "retrieval", "dit")
# part -> attributes of the AtlasVLA instance (modules or methods) and functions of its network module
MODULE_PARTS = {
    "vision": ["vision"],
    "depth": ["depth_head", "depth_estimator"],
    "keypoints": ["keypoints"],
    "backbone": ["backbone"],
    "retrieval": ["ego_retrieval", "world_retrieval"],
    "dit": ["sample"],
}
# part -> (module of the model package, its functions)
FUNCTION_PARTS = {
    "preprocess": ("policy", ["preprocess"]),
    "depth": ("network", ["sensor_confidence", "patch_depth"]),
    "memory": ("network", ["update_world_memory", "consolidate"]),
}
ORT_MODULE_PARTS = {
    "perception": ["perceive"],
    "retrieval": ["ego_retrieval", "world_retrieval"],
    "dit": ["sample"],
}
ORT_FUNCTION_PARTS = {k: FUNCTION_PARTS[k] for k in ("preprocess", "memory")}
GRAPHS = "graphs"  # ONNX Runtime rows: the CPU time inside the graphs' run calls (overlaps the parts)


def ort_gemm_roof(threads: int, n: int = 1024, repeats: int = 10) -> dict[str, float]:
    """Median GFLOP/s of ONNX Runtime's fp32 n^3 MatMul at `threads` intra-op threads (wall clock, and CPU
    time of the calling thread: at 1 thread ORT computes on it)."""
    import onnx
    import onnxruntime as ort
    from onnx import TensorProto, helper

    graph = helper.make_graph(
        [helper.make_node("MatMul", ["a", "b"], ["c"])],
        "gemm",
        [helper.make_tensor_value_info(x, TensorProto.FLOAT, [n, n]) for x in ("a", "b")],
        [helper.make_tensor_value_info("c", TensorProto.FLOAT, [n, n])],
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    onnx.checker.check_model(model)
    so = ort.SessionOptions()
    so.intra_op_num_threads, so.inter_op_num_threads = threads, 1
    sess = ort.InferenceSession(model.SerializeToString(), so, providers=["CPUExecutionProvider"])
    rng = np.random.default_rng(0)
    feed = {x: rng.standard_normal((n, n), dtype=np.float32) for x in ("a", "b")}
    return matmul_gflops(lambda: sess.run(None, feed), n, repeats)


def load_model_package(folder: str, name: str = "reference_model") -> ModuleType:
    """Import a model/ folder (another checkout's) as package `name`; returns its policy module."""
    init = Path(folder) / "__init__.py"
    spec = importlib.util.spec_from_file_location(name, init, submodule_search_locations=[str(folder)])
    if spec is None or spec.loader is None:
        raise SystemExit(f"{folder} is not a model package")
    pkg = importlib.util.module_from_spec(spec)
    sys.modules[name] = pkg
    spec.loader.exec_module(pkg)
    return importlib.import_module(name + ".policy")


class PartTimer:
    """Times (and optionally counts the FLOPs of) the parts of a step by wrapping the model's modules,
    its `sample` method and the network module's functions for the duration of a `with` block. For an
    ONNX Runtime policy it also sums the CPU time spent inside its graphs' `run` calls (`GRAPHS`), which
    the parts include: the step's time if all the torch and Python work between the graphs took none."""

    def __init__(self, policy: Any, policy_module: ModuleType, ort: bool = False) -> None:
        self.policy = policy
        self.package = policy_module.__name__.rsplit(".", 1)[0]
        self.module_parts = ORT_MODULE_PARTS if ort else MODULE_PARTS
        self.function_parts = ORT_FUNCTION_PARTS if ort else FUNCTION_PARTS
        self.ms: dict[str, float] = defaultdict(float)
        self.flops: dict[str, int] = defaultdict(int)
        self.count_flops = False
        self.ort = ort

    def _wrap(self, part: str, fn: Callable[..., Any]) -> Callable[..., Any]:
        @functools.wraps(fn)
        def timed(*args: Any, **kwargs: Any) -> Any:
            t0 = time.thread_time()
            if self.count_flops:
                with FlopCounterMode(display=False) as fc:
                    out = fn(*args, **kwargs)
                self.flops[part] += fc.get_total_flops()
            else:
                out = fn(*args, **kwargs)
            self.ms[part] += (time.thread_time() - t0) * 1e3
            return out

        return timed

    @contextlib.contextmanager
    def installed(self) -> Iterator[PartTimer]:
        # the parts live on the network, or for an ONNX Runtime policy on its runtime (model/runtime.py; a
        # reference checkout from before runtimes were composed keeps them on its network subclass)
        runtime = getattr(self.policy, "runtime", None)
        owner = runtime if self.ort and getattr(runtime, "name", "") == "onnx" else self.policy.model
        undo: list[Callable[[], None]] = []
        for part, names in self.module_parts.items():
            for name in names:
                obj = getattr(owner, name, None)
                if obj is None:
                    continue
                if isinstance(obj, torch.nn.Module):
                    orig = obj.forward
                    obj.forward = self._wrap(part, orig)
                    undo.append(lambda obj=obj: delattr(obj, "forward"))
                else:  # a bound method: shadow it on the instance
                    object.__setattr__(owner, name, self._wrap(part, obj))
                    undo.append(lambda name=name: object.__delattr__(owner, name))
        for part, (module_name, names) in self.function_parts.items():
            module = importlib.import_module(f"{self.package}.{module_name}")
            for name in names:
                fn = getattr(module, name, None)
                if fn is not None:
                    setattr(module, name, self._wrap(part, fn))
                    undo.append(lambda module=module, name=name, fn=fn: setattr(module, name, fn))
        if self.ort:
            ort_parts = importlib.import_module(f"{self.package}.onnx_runtime").ort_parts

            for part in ort_parts(self.policy).values():
                session = part.session
                session.run = self._wrap(GRAPHS, session.run)  # shadows the class's method on this instance
                undo.append(lambda session=session: delattr(session, "run"))
        try:
            yield self
        finally:
            for u in reversed(undo):
                u()

    def reset(self) -> None:
        self.ms.clear()
        self.flops.clear()


def make_spec(policy_module: ModuleType, i: int, size: int) -> Any:
    f = (size / 2) / np.tan(np.radians(30))
    h2e = np.eye(4)
    h2e[:3, 3] = [0.06, 0.0, -0.08]
    return policy_module.EpisodeSpec("put the red cube in the tray", f, f, size / 2, size / 2, size, size, h2e, i)


def make_obs(policy_module: ModuleType, rng: np.random.Generator, t: int, size: int, depth: bool) -> Any:
    pose = np.eye(4)
    pose[:3, :3] = np.diag([1.0, -1.0, -1.0])
    pose[:3, 3] = [0.4 + 0.005 * t, 0.1 * np.sin(t / 10), 0.3]
    d = rng.uniform(0.2, 0.5, (size, size)).astype(np.float32) if depth else None
    return policy_module.Observation(rng.integers(0, 256, (size, size, 3), dtype=np.uint8), pose, 0.0, t, d)


class Case:
    """One implementation at one batch size: a warmed-up state and the observations it is stepped with."""

    def __init__(
        self,
        label: str,
        policy: Any,
        policy_module: ModuleType,
        batch: int,
        a: argparse.Namespace,
        twin: Any | None = None,
    ) -> None:
        """twin: for an ONNX Runtime policy, the torch policy with the same weights that counts its FLOPs."""
        self.label, self.policy, self.batch = label, policy, batch
        self.ort = twin is not None
        self.parts = ORT_PARTS if self.ort else PARTS
        self.timer = PartTimer(policy, policy_module, ort=self.ort)
        self.flop_policy = policy if twin is None else twin
        self.flop_timer = self.timer if twin is None else PartTimer(twin, policy_module, ort=True)
        rng = np.random.default_rng(0)
        make = functools.partial(make_obs, policy_module, size=a.image_size, depth=not a.no_depth)
        state = policy.new_state([make_spec(policy_module, i, a.image_size) for i in range(batch)])
        with torch.inference_mode():
            for t in range(a.warmup_steps):
                state = policy.step(state, [make(rng, t) for _ in range(batch)]).state
        self.state = state
        self.obs = [make(rng, a.warmup_steps) for _ in range(batch)]
        self.world_tokens = [int(n) for n in state.memory.world.num_tokens()]
        self.step_ms: list[float] = []
        self.step_cpu_ms: list[float] = []
        self.part_ms: dict[str, list[float]] = defaultdict(list)
        self.flops: dict[str, int] = {}
        self.total_flops = 0
        self.actions: np.ndarray | None = None

    def count(self) -> None:
        # FLOPs are counted at float32 (the same ops; FlopCounterMode's einsum decomposition does not see autocast)
        precision = getattr(self.flop_policy, "precision", "float32")
        if precision != "float32":
            self.flop_policy.set_precision("float32")
        try:
            self._count()
        finally:
            if precision != "float32":
                self.flop_policy.set_precision(precision)

    def _count(self) -> None:
        if self.ort:  # the twin's first step at this batch builds its per-call caches (e.g. the DiT's folded weights)
            with torch.inference_mode():
                self.flop_policy.step(self.state, self.obs)
        with torch.inference_mode(), self.flop_timer.installed():
            self.flop_timer.count_flops = True
            with FlopCounterMode(display=False) as fc:
                self.actions = self.flop_policy.step(self.state, self.obs).actions
            self.flop_timer.count_flops = False
        self.total_flops = int(fc.get_total_flops())
        self.flops = dict(self.flop_timer.flops)
        self.flop_timer.reset()
        if self.ort:  # the actions of the policy timed, not of its torch twin
            with torch.inference_mode():
                self.actions = self.policy.step(self.state, self.obs).actions

    def run(self, with_parts: bool) -> None:
        with torch.inference_mode(), contextlib.ExitStack() as stack:
            if with_parts:
                stack.enter_context(self.timer.installed())
            self.timer.reset()
            t0, c0 = time.perf_counter(), time.thread_time()
            self.policy.step(self.state, self.obs)
            dt, dc = (time.perf_counter() - t0) * 1e3, (time.thread_time() - c0) * 1e3
        if with_parts:
            parts = dict(self.timer.ms)
            for p in self.parts:
                self.part_ms[p].append(parts.get(p, 0.0))
            if self.ort:
                self.part_ms[GRAPHS].append(parts.get(GRAPHS, 0.0))
            self.part_ms["other"].append(dc - sum(parts.get(p, 0.0) for p in self.parts))
        else:
            self.step_ms.append(dt)
            self.step_cpu_ms.append(dc)

    def summary(self, roof: dict[str, float]) -> dict[str, Any]:
        ms, cpu_ms = float(np.median(self.step_ms)), float(np.median(self.step_cpu_ms))
        gflop = self.total_flops / 1e9
        parts = {}
        for p in (*self.parts, "other"):
            pms = float(np.median(self.part_ms[p])) if self.part_ms[p] else 0.0
            pg = self.flops.get(p, 0) / 1e9
            parts[p] = {"cpu_ms": pms, "gflop": pg, "gflops": pg / (pms / 1e3) if pms > 0 else 0.0}
        extra: dict[str, Any] = {}
        if self.ort and self.part_ms[GRAPHS]:
            g_ms = float(np.median(self.part_ms[GRAPHS]))
            extra = {"graphs_cpu_ms": g_ms, "roof_ratio_graphs_only": gflop / (g_ms / 1e3) / roof["cpu"]}
        return {
            "impl": self.label,
            "runtime": "onnx" if self.ort else "torch",
            "batch": self.batch,
            "world_tokens": self.world_tokens,
            "step_ms": ms,
            "step_cpu_ms": cpu_ms,
            "step_ms_per_episode": ms / self.batch,
            "gflop": gflop,
            "gflops": gflop / (ms / 1e3),
            "roof_ratio": gflop / (ms / 1e3) / roof["wall"],
            "roof_ratio_cpu": gflop / (cpu_ms / 1e3) / roof["cpu"],
            "parts": parts,
            **extra,
        }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--threads", type=int, nargs="+", default=[1])
    ap.add_argument("--batch", type=int, nargs="+", default=[1, 8])
    ap.add_argument("--repeats", type=int, default=30)
    ap.add_argument("--warmup-steps", type=int, default=20, help="steps of each episode before timing")
    ap.add_argument("--image-size", type=int, default=128, help="frame size sent to the policy")
    ap.add_argument("--no-depth", action="store_true", help="send no sensor depth (the learned depth head runs)")
    ap.add_argument("--checkpoint", default=str(current_policy.DEFAULT_CHECKPOINT), help="default: the bundled one")
    ap.add_argument("--preset", default=None, help="a fresh preset (random weights) instead of --checkpoint")
    ap.add_argument("--reference", default=None, help="another model/ folder to time against, same weights")
    ap.add_argument(
        "--precision",
        nargs="+",
        default=["float32"],
        choices=["float32", "bfloat16"],
        help="time the current code at each (AtlasPolicy.set_precision), interleaved; ratios against the fp32 roof",
    )
    ap.add_argument(
        "--onnx", default=None, metavar="DIR", help="also time ONNX Runtime over the export in DIR (made if missing)"
    )
    ap.add_argument(
        "--onnx-reference",
        default=None,
        metavar="DIR",
        help="another export of the same checkpoint (e.g. by another commit's exporter), timed with --onnx's",
    )
    ap.add_argument("--json", default=None, help="also write the JSON here")
    a = ap.parse_args()
    if a.onnx_reference and not a.onnx:
        ap.error("--onnx-reference needs --onnx")

    def build(module: ModuleType) -> Any:
        if a.preset:
            return module.AtlasPolicy.from_preset(a.preset, seed=0)
        return module.AtlasPolicy.from_checkpoint(a.checkpoint)

    impls: list[tuple[str, Any, ModuleType]] = []
    for prec in a.precision:
        pol = build(current_policy).set_precision(prec)
        impls.append(("current" if prec == "float32" else f"cur-{prec[:4]}", pol, current_policy))
    if a.reference:
        ref_module = load_model_package(a.reference)
        ref = build(ref_module)
        ref.model.load_state_dict(impls[0][1].model.state_dict())  # same weights for a fresh preset too
        impls.append(("reference", ref, ref_module))
    twin = None
    if a.onnx:
        from atlasvla.model.onnx_runtime import with_runtime

        twin = build(current_policy)  # float32 torch, the FLOP counter of the ORT rows
        twin.model.load_state_dict(impls[0][1].model.state_dict())
        with_runtime(twin, "onnx", a.onnx)  # export now (when missing), before any timing

    roofs = {th: gemm_roof(th) for th in sorted({1, 2, *a.threads})}
    ort_roofs = {th: ort_gemm_roof(th) for th in sorted({1, *a.threads})} if a.onnx else {}
    roofs_bf16 = {th: gemm_roof(th, dtype=torch.bfloat16) for th in sorted({1, *a.threads})}
    rows: list[dict[str, Any]] = []
    for th in a.threads:
        torch.set_num_threads(th)
        row_ort = row_ort_ref = None
        if twin is not None:
            from atlasvla.model.onnx_runtime import attach_onnx

            row_ort = attach_onnx(twin, a.onnx, threads=th)
            if a.onnx_reference:
                row_ort_ref = attach_onnx(twin, a.onnx_reference, threads=th)
        for B in a.batch:
            cases = [Case(label, pol, mod, B, a) for label, pol, mod in impls]
            if row_ort is not None:  # after the precisions, before the reference (which stays last)
                cases.insert(len(a.precision), Case("onnx", row_ort, current_policy, B, a, twin=twin))
            if row_ort_ref is not None:  # right after the ONNX row
                cases.insert(len(a.precision) + 1, Case("onnx-ref", row_ort_ref, current_policy, B, a, twin=twin))
            for c in cases:
                c.count()
            for i in range(a.repeats + 3):  # interleaved; the first 3 warm up
                for c in cases:
                    c.run(with_parts=False)
                    c.run(with_parts=True)
                if i < 3:
                    for c in cases:
                        c.step_ms.clear()
                        c.step_cpu_ms.clear()
                        c.part_ms.clear()
            after = gemm_roof(th)  # again after the step timings; the mean of both is this row's roof
            roof = {k: (roofs[th][k] + after[k]) / 2 for k in after}
            best = roof["wall"]
            if a.onnx:
                ort_after = ort_gemm_roof(th)
                ort_roof = {k: (ort_roofs[th][k] + ort_after[k]) / 2 for k in ort_after}
                best = max(best, ort_roof["wall"])
            for c in cases:
                row = c.summary(roof)
                row.update(threads=th, roof_gflops=roof["wall"], roof_gflops_cpu=roof["cpu"])
                if a.onnx:
                    row.update(ort_roof_gflops=ort_roof["wall"], roof_ratio_best=row["gflops"] / best)
                rows.append(row)
            if row_ort is not None:  # ONNX Runtime against torch float32, same batch
                o, oc = rows[-len(cases) + len(a.precision)], cases[len(a.precision)]
                assert cases[0].actions is not None and oc.actions is not None
                o["max_abs_action_diff_vs_current"] = float(np.abs(oc.actions - cases[0].actions).max())
                o["speedup_vs_current"] = rows[-len(cases)]["step_ms"] / o["step_ms"]
                o["speedup_vs_current_cpu"] = rows[-len(cases)]["step_cpu_ms"] / o["step_cpu_ms"]
            if row_ort_ref is not None:  # the export under test against the reference export, same batch
                o, oref = rows[-len(cases) + len(a.precision)], rows[-len(cases) + len(a.precision) + 1]
                oc, orc = cases[len(a.precision)], cases[len(a.precision) + 1]
                assert oc.actions is not None and orc.actions is not None
                o["max_abs_action_diff_vs_onnx_reference"] = float(np.abs(oc.actions - orc.actions).max())
                o["speedup_vs_onnx_reference"] = oref["step_ms"] / o["step_ms"]
                o["speedup_vs_onnx_reference_cpu"] = oref["step_cpu_ms"] / o["step_cpu_ms"]
                o["part_speedup_vs_onnx_reference"] = {
                    p: oref["parts"][p]["cpu_ms"] / v["cpu_ms"] for p, v in o["parts"].items() if v["cpu_ms"] > 0
                }
            cur = rows[-len(cases)]
            for k in range(1, len(a.precision)):  # the other precisions against float32, same batch
                other, oc = rows[-len(cases) + k], cases[k]
                assert cases[0].actions is not None and oc.actions is not None
                other["max_abs_action_diff_vs_current"] = float(np.abs(oc.actions - cases[0].actions).max())
                other["speedup_vs_current"] = cur["step_ms"] / other["step_ms"]
                other["speedup_vs_current_cpu"] = cur["step_cpu_ms"] / other["step_cpu_ms"]
            if a.reference:  # the reference's FLOPs are the same work, done by the current code in its time
                ref = rows[-1]
                assert cases[0].actions is not None and cases[-1].actions is not None
                ref["max_abs_action_diff_vs_current"] = float(np.abs(cases[-1].actions - cases[0].actions).max())
                cur["speedup_vs_reference"] = ref["step_ms"] / cur["step_ms"]
                cur["speedup_vs_reference_cpu"] = ref["step_cpu_ms"] / cur["step_cpu_ms"]
                cur["roof_ratio_at_reference_flops"] = cur["roof_ratio"] * ref["gflop"] / cur["gflop"]
                cur["roof_ratio_cpu_at_reference_flops"] = cur["roof_ratio_cpu"] * ref["gflop"] / cur["gflop"]

    result = {
        "checkpoint": None if a.preset else a.checkpoint,
        "preset": a.preset or impls[0][1].config.preset,
        "reference": a.reference,
        "onnx": a.onnx,
        "onnx_reference": a.onnx_reference,
        "repeats": a.repeats,
        "warmup_steps": a.warmup_steps,
        "image_size": a.image_size,
        "sensor_depth": not a.no_depth,
        "roof_gflops_at_start": roofs,
        "roof_gflops_bf16_at_start": roofs_bf16,
        "ort_roof_gflops_at_start": ort_roofs,
        "rows": rows,
        "targets": {"roof_ratio_1ep": 0.5, "roof_ratio_8ep": 0.7},
    }
    print(
        f"{'impl':>9} {'thr':>3} {'B':>2} {'wall ms':>8} {'cpu ms':>7} {'GFLOP':>6} {'roof':>5} {'ratio':>6} "
        f"{'cpu roof':>8} {'ratio':>6}" + (f" {'ORT roof':>8} {'best':>5}" if a.onnx else "")
    )
    for r in rows:
        print(
            f"{r['impl']:>9} {r['threads']:>3} {r['batch']:>2} {r['step_ms']:>8.1f} {r['step_cpu_ms']:>7.1f} "
            f"{r['gflop']:>6.3f} {r['roof_gflops']:>5.0f} {r['roof_ratio']:>6.3f} {r['roof_gflops_cpu']:>8.0f} "
            f"{r['roof_ratio_cpu']:>6.3f}"
            + (f" {r['ort_roof_gflops']:>8.0f} {r['roof_ratio_best']:>5.3f}" if a.onnx else "")
        )
        parts = ", ".join(f"{p} {v['cpu_ms']:.1f}/{v['gflop'] * 1e3:.0f}" for p, v in r["parts"].items())
        print(f"{'':>13} parts: {parts}")
        if "graphs_cpu_ms" in r:
            print(
                f"{'':>13} inside the graphs: {r['graphs_cpu_ms']:.1f} ms, "
                f"ratio {r['roof_ratio_graphs_only']:.3f} (the cpu ratio if the work between them took no time)"
            )
        if "speedup_vs_current" in r:
            print(
                f"{'':>13} vs float32: {r['speedup_vs_current']:.2f}x wall, {r['speedup_vs_current_cpu']:.2f}x cpu; "
                f"max |action diff| {r['max_abs_action_diff_vs_current']:.2e}"
            )
        if "speedup_vs_onnx_reference" in r:
            per_part = ", ".join(f"{p} {x:.2f}x" for p, x in r["part_speedup_vs_onnx_reference"].items())
            print(
                f"{'':>13} vs the reference export: {r['speedup_vs_onnx_reference']:.2f}x wall, "
                f"{r['speedup_vs_onnx_reference_cpu']:.2f}x cpu (parts: {per_part}); "
                f"max |action diff| {r['max_abs_action_diff_vs_onnx_reference']:.2e}"
            )
        if "speedup_vs_reference" in r:
            print(
                f"{'':>13} speedup {r['speedup_vs_reference']:.2f}x wall, {r['speedup_vs_reference_cpu']:.2f}x cpu; "
                f"ratio at the reference's FLOPs {r['roof_ratio_at_reference_flops']:.3f} wall, "
                f"{r['roof_ratio_cpu_at_reference_flops']:.3f} cpu"
            )
    print(
        "ratio = FLOPs of the step / its median time / the roof (wall clock; cpu: the thread's CPU time, which\n"
        "a busy machine disturbs less); best: against the higher of torch's and ORT's roof.\n"
        "parts: median CPU ms / MFLOP of each part, from separate instrumented repeats"
    )
    print(json.dumps(result))
    if a.json:
        Path(a.json).write_text(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
