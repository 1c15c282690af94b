"""Run a policy's per-step parts in ONNX Runtime (CPU execution provider).

    policy = AtlasPolicy.default()
    onnx_policy = attach_onnx(policy, folder, threads=1)   # folder from onnx_export.export_onnx
    out = onnx_policy.step(state, obs)                       # same API, same state, same noise

`attach_onnx` returns a new `AtlasPolicy` over the same network whose runtime (runtime.py) is an `OnnxRuntime`:
its perception (the exported `perception` graph when every episode of a batch sent depth, else
`perception_mixed`, which estimates the missing depth in the graph), retrievals and DDIM loop (the exported
`sampler`; the `denoiser` part for other step counts or guidance scales) run in ORT sessions; everything else
(preprocessing, memory updates) is the network's own torch code and weights, shared with `policy`, which is left
as it was (its runtime is its own). Only the CPU is supported.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import onnxruntime as ort
import torch
import torch.nn as nn

from .network import AtlasVLA, Conditions, Percept, StepBatch, StepParts, guided_ddim
from .onnx_export import MANIFEST, PARTS, PRECISIONS, OnnxExportError, check_manifest, export_once, read_manifest
from .retrieval import compact

if TYPE_CHECKING:
    from .policy import AtlasPolicy

__all__ = ["ONNX_PARTS", "RUNTIMES", "OnnxRuntime", "OrtPart", "attach_onnx", "describe", "runtime_of", "with_runtime"]

RUNTIMES = ("torch", "onnx")
ONNX_PARTS: tuple[str, ...] = PARTS


def session_options(threads: int) -> ort.SessionOptions:
    """Sequential execution, `threads` intra-op threads (not spinning while idle), all graph optimisations."""
    if threads < 1:
        raise ValueError(f"threads must be >= 1, got {threads}")
    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    so.inter_op_num_threads = 1
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    so.log_severity_level = 3  # errors only
    # torch runs between the ORT calls of a step: idle ORT workers sleep instead of spinning on its cores
    so.add_session_config_entry("session.intra_op.allow_spinning", "0")
    return so


def _np(t: torch.Tensor) -> np.ndarray:
    return t.detach().cpu().contiguous().numpy()


def trim_text_padding(text_ids: torch.Tensor, text_mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Drop the trailing padding columns (masked anyway), as the torch backbone does before its blocks."""
    n = int(text_mask.sum(1).max())
    return text_ids[:, :n], text_mask[:, :n]


class OrtPart:
    """One exported graph in an ORT session: named torch tensors in, torch tensors out."""

    def __init__(self, path: str | Path, inputs: list[str], threads: int = 1) -> None:
        self.path = Path(path)
        self.session = ort.InferenceSession(str(path), session_options(threads), providers=["CPUExecutionProvider"])
        have = [i.name for i in self.session.get_inputs()]
        if have != list(inputs):
            raise OnnxExportError(f"{path}: inputs {have} differ from the manifest's {inputs}")
        self.inputs = list(inputs)

    def __call__(self, *tensors: torch.Tensor) -> list[torch.Tensor]:
        feeds = {n: _np(t) for n, t in zip(self.inputs, tensors, strict=True)}
        return [torch.from_numpy(np.asarray(y)) for y in self.session.run(None, feeds)]


class OrtVision(nn.Module):
    """The vision encoder: image [B, 3, S, S] in [0, 1] -> tokens [B, P, Dv]."""

    def __init__(self, part: OrtPart) -> None:
        super().__init__()
        self.part = part

    def forward(self, img: torch.Tensor) -> torch.Tensor:
        return self.part(img)[0]


class OrtBackbone(nn.Module):
    """The backbone, called as the torch one (text, visual, world | None, proprio | None, queries) -> Z_ego."""

    def __init__(self, part: OrtPart, trim_text: bool) -> None:
        super().__init__()
        self.part, self.trim_text = part, trim_text

    def forward(
        self,
        text_ids: torch.Tensor,
        text_mask: torch.Tensor,
        visual: torch.Tensor,
        world: torch.Tensor | None,
        proprio: torch.Tensor | None,
        queries: torch.Tensor,
    ) -> torch.Tensor:
        if self.trim_text:
            text_ids, text_mask = trim_text_padding(text_ids, text_mask)
        xs = [text_ids, text_mask, visual] + [x for x in (world, proprio) if x is not None] + [queries]
        return self.part(*xs)[0]


class OrtRetrieval(nn.Module):
    """A memory retrieval: queries [B, Nq, D], memory [B, M, D], valid [B, M] -> [B, Nq, D]. The memory is
    compacted to its valid entries here (exact: masked keys add nothing), at least one slot kept."""

    def __init__(self, part: OrtPart) -> None:
        super().__init__()
        self.part = part

    def forward(self, queries: torch.Tensor, memory: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
        memory, valid = compact(memory, valid)
        if memory.shape[1] == 0:  # nothing valid anywhere: one masked slot (the graph's null token answers)
            memory = memory.new_zeros(memory.shape[0], 1, memory.shape[2])
            valid = valid.new_zeros(valid.shape[0], 1)
        return self.part(queries, memory, valid)[0]


class OrtDenoiser(nn.Module):
    """The DiT denoiser as one call per DDIM step: (a_k, k, c_ego, c_world, goal, goal_keep) -> eps."""

    def __init__(self, part: OrtPart, goal: bool) -> None:
        super().__init__()
        self.part, self.goal = part, goal

    def forward(
        self,
        a_k: torch.Tensor,
        k: torch.Tensor,
        c_ego: torch.Tensor,
        c_world: torch.Tensor,
        goal: torch.Tensor | None = None,
        goal_keep: torch.Tensor | None = None,
    ) -> torch.Tensor:
        xs = [a_k, k, c_ego, c_world]
        if self.goal:
            if goal is None:
                raise ValueError("this denoiser was exported with a goal input")
            keep = torch.ones(a_k.shape[0], dtype=torch.bool) if goal_keep is None else goal_keep.bool()
            xs += [goal, keep]
        return self.part(*xs)[0]


class OnnxRuntime:
    """The exported parts of `model` in ORT sessions (`attach_onnx` builds it); a part not attached is the
    network's own. `sample` at the config's DDIM steps and guidance scale runs the exported `sampler` graph (its
    batch-1 trace for one episode); other settings run the DDIM loop over the `denoiser` part."""

    name = "onnx"

    def __init__(
        self,
        model: AtlasVLA,
        sessions: dict[str, OrtPart],
        *,
        trim_text: bool,
        precision: str,
        denoiser_goal: bool,
    ) -> None:
        self.model = model
        self.sessions = dict(sessions)  # part name -> its session (onnx_export.PARTS)
        self.trim_text = trim_text
        self.precision = precision  # of the export: "int8" = the perception graphs' GEMM weights in int8
        g = self.sessions.get
        self.vision = OrtVision(g("vision")) if "vision" in self.sessions else None  # type: ignore[arg-type]
        self.backbone = OrtBackbone(self.sessions["backbone"], trim_text) if "backbone" in self.sessions else None
        self.ego_retrieval = OrtRetrieval(self.sessions["ego_retrieval"]) if "ego_retrieval" in self.sessions else None
        self.world_retrieval = (
            OrtRetrieval(self.sessions["world_retrieval"]) if "world_retrieval" in self.sessions else None
        )
        self.denoiser = OrtDenoiser(self.sessions["denoiser"], denoiser_goal) if "denoiser" in self.sessions else None

    @property
    def parts(self) -> StepParts:
        m = self.model
        return StepParts(
            self.perceive,
            m.ego_retrieval if self.ego_retrieval is None else self.ego_retrieval,
            m.world_retrieval if self.world_retrieval is None else self.world_retrieval,
            self.sample,
        )

    def perceive(self, b: StepBatch) -> Percept:
        """The `perception` graph when every episode sent depth, else `perception_mixed`; without those parts the
        network's perception over the `vision` and `backbone` parts (or its own modules)."""
        name = "perception" if bool(b.has_depth.all()) else "perception_mixed"
        part = self.sessions.get(name)
        if part is None:
            return self.model.perceive(b, vision=self.vision, backbone=self.backbone)
        text_ids, text_mask = b.text_ids, b.text_mask
        if self.trim_text:
            text_ids, text_mask = trim_text_padding(text_ids, text_mask)
        have = dict(
            image=b.image,
            depth=b.depth,
            has_depth=b.has_depth,
            K=b.K,
            hand_to_camera=b.hand_to_camera,
            ee_pose=b.ee_pose,
            gripper=b.gripper,
            step=b.step,
            text_ids=text_ids,
            text_mask=text_mask,
        )
        out = part(*(have[n] for n in part.inputs))
        kp_cond = out[5] if len(out) > 5 else None
        return Percept(out[0], out[1], out[2], out[3], out[4], kp_cond, {})

    @torch.no_grad()
    def sample(
        self, cond: Conditions, noise: torch.Tensor, steps: int | None = None, cfg_scale: float | None = None
    ) -> torch.Tensor:
        """Normalised actions [B, T, A] from noise [B, T, A], as `AtlasVLA.sample`."""
        cfg = self.model.cfg
        same = steps in (None, cfg.ddim_steps) and cfg_scale in (None, cfg.cfg_scale)
        graph = self.sessions.get("sampler_1") if noise.shape[0] == 1 else None
        graph = graph or self.sessions.get("sampler")
        if graph is not None and same:
            return graph(cond.ego, cond.world, noise)[0].to(noise.device)
        if self.denoiser is None:
            return self.model.sample(cond, noise, steps, cfg_scale)
        s = cfg.cfg_scale if cfg_scale is None else cfg_scale
        sched = self.model.inference_scheduler(steps)
        c_ego, c_world, goal, keep = self.model.guidance_inputs(cond, s)
        denoiser = self.denoiser

        def denoise(x: torch.Tensor, i: int, k: int) -> torch.Tensor:
            kk = torch.full((c_ego.shape[0],), k, dtype=torch.long, device=noise.device)
            return denoiser(x, kk, c_ego, c_world, goal, keep)

        return guided_ddim(denoise, noise, sched, s)

    def describe(self) -> dict[str, Any]:
        return {
            "runtime": "onnx",
            "precision": self.precision,
            "parts": {
                k: {"file": str(p.path), "threads": p.session.get_session_options().intra_op_num_threads}
                for k, p in self.sessions.items()
            },
        }


def attach_onnx(
    policy: AtlasPolicy,
    folder: str | Path,
    threads: int = 1,
    export_if_missing: bool = False,
    parts: Sequence[str] = ONNX_PARTS,
    precision: str | None = None,
) -> AtlasPolicy:
    """A policy over the same network that runs the per-step parts exported in `folder` in ORT (`threads`
    intra-op threads each).

    parts: which of them (default all; `sampler` is the DDIM loop, `sampler_1` the same at batch 1, `denoiser`
    the per-call fallback for other DDIM settings).
    Refuses (OnnxExportError) a folder exported from another checkpoint or config, or altered since.
    export_if_missing: export `policy` into `folder` first when the folder holds no export yet (at `precision`,
    float32 when None).
    precision: "float32" or "int8" (onnx_export's PRECISIONS): refuse an export of the other; None takes either."""
    from .policy import AtlasPolicy

    unknown = sorted(set(parts) - set(ONNX_PARTS))
    if unknown:
        raise ValueError(f"unknown parts {unknown}; choose from {list(ONNX_PARTS)}")
    if policy.device.type != "cpu":
        raise OnnxExportError(f"the ONNX runtime runs on the CPU; this policy is on {policy.device}")
    folder = Path(folder)
    if precision is not None and precision not in PRECISIONS:
        raise ValueError(f"precision must be one of {list(PRECISIONS)}, got {precision!r}")
    if export_if_missing and not (folder / MANIFEST).exists():
        export_once(policy, folder, precision=precision or "float32")  # one export however many processes ask
    manifest = read_manifest(folder)
    check_manifest(manifest, policy)
    if precision is not None and manifest["precision"] != precision:
        raise OnnxExportError(
            f"the export in {folder} is {manifest['precision']}, {precision} was asked for: serve it with precision"
            f" {manifest['precision']}, or export {precision} (atlasvla export-onnx --precision {precision})"
        )
    sessions = {}
    for name in parts:
        p = manifest["parts"][name]
        sessions[name] = OrtPart(folder / p["file"], p["inputs"], threads)
    runtime = OnnxRuntime(
        policy.model,
        sessions,
        trim_text=bool(manifest["trim_text"]),
        precision=str(manifest["precision"]),
        denoiser_goal="goal" in manifest["parts"]["denoiser"]["inputs"],
    )
    return AtlasPolicy(policy.model, policy.stats, policy.checkpoint_id, "cpu", runtime=runtime)


def runtime_of(policy: AtlasPolicy) -> str:
    """'onnx' for a policy from `attach_onnx`, else 'torch'."""
    return str(policy.runtime.name)


def with_runtime(
    policy: AtlasPolicy,
    runtime: str,
    folder: str | Path | None = None,
    threads: int = 1,
    parts: Sequence[str] = ONNX_PARTS,
) -> AtlasPolicy:
    """`policy` itself for runtime 'torch'; for 'onnx' the `attach_onnx` policy over `folder` (required),
    exported there first if it holds no export yet."""
    if runtime not in RUNTIMES:
        raise ValueError(f"runtime must be one of {RUNTIMES}, got {runtime!r}")
    if runtime == "torch":
        return policy
    if folder is None:
        raise ValueError("runtime 'onnx' needs the folder of an ONNX export (or one to export into)")
    return attach_onnx(policy, folder, threads, export_if_missing=True, parts=parts)


def ort_parts(policy: AtlasPolicy) -> dict[str, OrtPart]:
    """The ORT sessions a policy runs, by part name (empty for a torch policy)."""
    rt = policy.runtime
    return dict(rt.sessions) if isinstance(rt, OnnxRuntime) else {}


def describe(policy: AtlasPolicy) -> dict[str, Any]:
    """The runtime, the perception's precision and, for ONNX, each part's graph file and intra-op threads."""
    rt = policy.runtime
    if not isinstance(rt, OnnxRuntime):
        return {"runtime": "torch", "precision": policy.precision}
    return rt.describe()
