"""ONNX export of the per-step parts of a policy: vision encoder, backbone, the two retrievals, the DiT.

    folder = export_onnx(policy, "build/onnx/tiny")        # or: python -m atlasvla.model.onnx_export --out DIR
    policy = attach_onnx(policy, folder)                   # onnx_runtime.py: the same step, these parts in ORT

The folder holds one `<part>.onnx` per part and `manifest.json`: the checkpoint id and config the graphs
were traced from, the opset, and each file's sha256. The manifest is written last, so a folder whose
export did not finish has none and is refused. Exporting the same checkpoint twice writes the same bytes.

Parts: `perception` (`AtlasVLA.perceive` for a batch whose every episode sent depth: vision encoder, patch
projection, 3D positions and their embeddings, keypoint stem, proprio token and backbone in one graph;
observation -> m_hat, P_t, c_t, E_temporal(t), Z_ego and the keypoint condition), `perception_mixed` (the
same for any batch: its `has_depth` input says which episodes sent depth, and the depth estimator, the
learned depth head or a `paper` config's Depth Anything, fills in the others), `vision`, `backbone`,
`ego_retrieval`, `world_retrieval` (each as the torch module is called; vision and backbone serve a policy
attached without the perception graphs), `denoiser` (one call of the DiT) and `sampler` (the whole DDIM
loop with guidance and the subgoal head at the config's steps and scale: C_ego, C_world, noise ->
normalised actions; traced from the sampler's prepared form, `ActionDenoiser.prepare` + `denoise`: the
conditions' share, each block's two cross-attentions folded over their contexts, once per chunk, then ten
steps of plain tensor ops), and `sampler_1`, the same loop traced at batch 1 with no dynamic axis (static
shapes let ORT fold the shape arithmetic of its ~100 reshapes per DDIM step; a single episode's chunk is
sampled through it, any other batch through `sampler`).

What stays in torch, and why:
- the memory updates (world-memory voxel fusion, ego consolidation): hashing, sorting and scatter into
  slots whose count depends on the data; no GEMMs, so little for a graph runtime to gain, and their state
  is torch tensors the server keeps and snapshots;
- compacting a memory to its valid entries (`retrieval.compact`, a data-dependent length): the ORT
  retrieval graphs take the compacted memory with a dynamic length.

Precision: "float32" keeps every graph float32; "int8" quantizes the vision encoder's and the backbone's
transformer blocks in the perception graphs (`perception`, `perception_mixed`, `vision`, `backbone`) dynamically with
ONNX Runtime's quantizer: MatMul and Gemm weights as int8 (per tensor, 7-bit range, so AVX2's u8 x s8 multiply-add
cannot saturate), activations quantized per call. The patch projection, the embeddings, the keypoint stem, the depth
head, the geometry, the retrievals, the denoiser and the samplers stay float32: the actions are computed in
float32 from int8-perceived conditions. The manifest records the choice; a policy asks for one
(`attach_onnx(..., precision=)`) and is refused an export of the other.

Graphs come from the TorchScript exporter (`dynamo=False`). The torch.export-based one needs the
`onnxscript` package and stops at the data-dependent lengths (memory compaction, the DDIM loop's guards:
GuardOnDataDependentSymNode), where this export relies on the tracer recording them as constants of a
full-length, all-valid example. Every input has a dynamic batch axis; the text (backbone) and memory
(retrievals) lengths are dynamic too.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch
import torch.nn as nn
from torch.onnx import symbolic_helper

from .backbone import TinyBackbone
from .checkpoint import config_from_json
from .config import ConfigError
from .dit import ActionDenoiser
from .network import AtlasVLA, Conditions, StepBatch

if TYPE_CHECKING:
    from .policy import AtlasPolicy

__all__ = [
    "FORMAT",
    "MANIFEST",
    "OPSET",
    "PARTS",
    "STATIC_BATCH",
    "INT8_PARTS",
    "PRECISIONS",
    "OnnxExportError",
    "PartSpec",
    "export_onnx",
    "read_manifest",
    "check_manifest",
]

FORMAT, VERSION, MANIFEST = "atlasvla-onnx", 1, "manifest.json"
OPSET = 20  # the first with a Gelu operator (the tanh GELU of the FFNs is one node, not six)
PARTS = (
    "perception", "perception_mixed", "vision", "backbone", "ego_retrieval", "world_retrieval", "denoiser", "sampler",
    "sampler_1",
)  # fmt: skip
# parts traced at one fixed batch (no dynamic axis): every shape is a constant, so ORT folds the shape arithmetic a
# dynamic batch needs (Shape, Gather, Unsqueeze, Concat before each reshape); the sampler's unrolled DDIM loop is
# the graph with the most of it. Used for that batch only, the dynamic graph for any other.
STATIC_BATCH = {"sampler_1": 1}
PERCEPTION_INPUTS = (
    "image", "depth", "has_depth", "K", "hand_to_camera", "ee_pose", "gripper", "step", "text_ids", "text_mask",
)  # fmt: skip
PRECISIONS = ("float32", "int8")  # of an export: every graph float32, or the perception graphs' GEMM weights int8
INT8_PARTS = ("perception", "perception_mixed", "vision", "backbone")
EXAMPLE_BATCH = 2  # traced at 2 so that no size-1 axis is mistaken for a broadcast


class OnnxExportError(ValueError):
    """An ONNX folder is missing, incomplete, altered, or was exported from another checkpoint or config."""


@dataclass(frozen=True)
class PartSpec:
    """One exported part: its graph's input and output names, in call order."""

    name: str
    inputs: tuple[str, ...]
    outputs: tuple[str, ...]

    @property
    def file(self) -> str:
        return f"{self.name}.onnx"


class _Backbone(nn.Module):
    """The backbone with exactly the inputs the config gives it (world and proprio tokens are optional)."""

    def __init__(self, backbone: nn.Module, world: bool, proprio: bool) -> None:
        super().__init__()
        self.backbone, self.world, self.proprio = backbone, world, proprio

    def forward(
        self, text_ids: torch.Tensor, text_mask: torch.Tensor, visual: torch.Tensor, *rest: torch.Tensor
    ) -> torch.Tensor:
        it = iter(rest)
        world = next(it) if self.world else None
        proprio = next(it) if self.proprio else None
        return self.backbone(text_ids, text_mask, visual, world, proprio, next(it))


class _Denoiser(nn.Module):
    """One denoiser call; with a goal head, the goal and its keep flag are inputs."""

    def __init__(self, denoiser: nn.Module, goal: bool) -> None:
        super().__init__()
        self.denoiser, self.goal = denoiser, goal

    def forward(
        self, a_k: torch.Tensor, k: torch.Tensor, c_ego: torch.Tensor, c_world: torch.Tensor, *goal: torch.Tensor
    ) -> torch.Tensor:
        return self.denoiser(a_k, k, c_ego, c_world, *goal) if self.goal else self.denoiser(a_k, k, c_ego, c_world)


class _Perception(nn.Module):
    """`AtlasVLA.perceive` as one graph; its inputs are named by `inputs` (PERCEPTION_INPUTS, less the
    gripper state where no proprio token reads it; with `has_depth` the depth estimator runs in the graph for
    the episodes that sent none, without it every episode is taken to have sent depth)."""

    def __init__(self, model: AtlasVLA, inputs: tuple[str, ...]) -> None:
        super().__init__()
        self.model, self.inputs = model, inputs

    def forward(self, *xs: torch.Tensor) -> tuple[torch.Tensor, ...]:
        x = dict(zip(self.inputs, xs, strict=True))
        step = x["step"]
        gripper = x["gripper"] if "gripper" in x else torch.zeros_like(step, dtype=torch.float32)
        mixed = "has_depth" in x  # the learned depth head in the graph, sensor depth where has_depth
        has_depth = x["has_depth"] if mixed else torch.ones_like(step, dtype=torch.bool)
        b = StepBatch(
            x["image"], x["depth"], has_depth, x["K"], x["hand_to_camera"], x["ee_pose"], gripper, step,
            x["text_ids"], x["text_mask"],
        )  # fmt: skip
        p = self.model.perceive(b, estimate=mixed)
        return (p.m_hat, p.pts, p.pconf, p.e_t, p.z_ego) + (() if p.kp_cond is None else (p.kp_cond,))


class _Sampler(nn.Module):
    """The whole DDIM loop with guidance at the config's steps and scale: (C_ego, C_world, noise) -> actions."""

    def __init__(self, model: AtlasVLA) -> None:
        super().__init__()
        self.model = model

    def forward(self, c_ego: torch.Tensor, c_world: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
        return self.model.sample(Conditions(c_ego, c_world), noise)


def _graphs(
    policy: AtlasPolicy,
) -> list[tuple[PartSpec, nn.Module, tuple[torch.Tensor, ...], dict[str, dict[int, str]]]]:
    """Each part: its spec, the module to trace, an example input and its dynamic axes."""
    m, c = policy.model, policy.config
    B, d, P, N = EXAMPLE_BATCH, c.d_model, c.tokens_per_frame, c.ego_queries
    g = torch.Generator().manual_seed(0)

    def rand(*shape: int) -> torch.Tensor:
        return torch.randn(*shape, generator=g)

    batch = {0: "batch"}
    world, proprio = not c.no_world, c.use_proprio_token
    bb_in = ("text_ids", "text_mask", "visual") + (("world",) if world else ()) + (("proprio",) if proprio else ())
    bb_in += ("queries",)
    # full-length text, all valid: the backbone's padding trim is then a no-op at any shorter length
    bb_ex: tuple[torch.Tensor, ...] = (
        torch.randint(0, 256, (B, c.max_text_tokens), generator=g),
        torch.ones(B, c.max_text_tokens, dtype=torch.bool),
    )
    bb_ex += (rand(B, P, d),) + ((rand(B, P, d),) if world else ()) + ((rand(B, 1, d),) if proprio else ())
    bb_ex += (rand(B, N, d),)
    bb_axes = {n: batch for n in bb_in} | {"text_ids": {0: "batch", 1: "text"}, "text_mask": {0: "batch", 1: "text"}}

    def retrieval(
        name: str, module: nn.Module, m_len: int
    ) -> tuple[PartSpec, nn.Module, tuple[torch.Tensor, ...], Any]:
        # every example entry valid: the graph keeps no compaction (the caller compacts)
        ex = (rand(B, N, d), rand(B, m_len, d), torch.ones(B, m_len, dtype=torch.bool))
        axes = {"queries": batch, "memory": {0: "batch", 1: "memory"}, "valid": {0: "batch", 1: "memory"}}
        return PartSpec(name, ("queries", "memory", "valid"), ("context",)), module, ex, axes | {"context": batch}

    S = c.image_size
    f = S / 2 / math.tan(math.radians(30))
    K = torch.tensor([[f, 0, S / 2], [0, f, S / 2], [0, 0, 1]]).expand(B, 3, 3).contiguous()
    pose = torch.eye(4).expand(B, 4, 4).clone()
    pose[:, :3, :3] = torch.diag(torch.tensor([1.0, -1.0, -1.0]))
    pose[:, :3, 3] = torch.tensor([[0.5, 0.0, 0.35], [0.45, 0.05, 0.3]])
    pc_all = dict(
        image=torch.rand(B, 3, S, S, generator=g),
        depth=0.25 + 0.2 * torch.rand(B, S, S, generator=g),
        has_depth=torch.tensor([True, False]),
        K=K,
        hand_to_camera=torch.eye(4).expand(B, 4, 4).contiguous(),
        ee_pose=pose,
        gripper=torch.tensor([0.0, 1.0]),
        step=torch.tensor([0, 7]),
        text_ids=bb_ex[0],
        text_mask=bb_ex[1],
    )
    pm_in = tuple(n for n in PERCEPTION_INPUTS if n != "gripper" or proprio)
    pc_in = tuple(n for n in pm_in if n != "has_depth")
    pc_ex, pm_ex = tuple(pc_all[n] for n in pc_in), tuple(pc_all[n] for n in pm_in)
    pc_out = ("m_hat", "pts", "pconf", "e_t", "z_ego") + (("kp_cond",) if m.keypoints is not None else ())
    pc_axes = {n: batch for n in pc_in + pc_out} | {k: bb_axes[k] for k in ("text_ids", "text_mask")}

    goal = m.denoiser.goal is not None
    dn_in = ("a_k", "k", "c_ego", "c_world") + (("goal", "goal_keep") if goal else ())
    dn_ex: tuple[torch.Tensor, ...] = (
        rand(B, c.chunk_len, c.action_dim),
        torch.tensor([90, 0]),
        rand(B, N, d),
        rand(B, N, d),
    )
    dn_ex += (rand(B, 3), torch.tensor([True, False])) if goal else ()
    return [
        (PartSpec("perception", pc_in, pc_out), _Perception(m, pc_in), pc_ex, pc_axes),
        (
            PartSpec("perception_mixed", pm_in, pc_out),
            _Perception(m, pm_in),
            pm_ex,
            pc_axes | {"has_depth": batch},
        ),
        (
            PartSpec("vision", ("image",), ("tokens",)),
            m.vision,
            (torch.rand(B, 3, c.image_size, c.image_size, generator=g),),
            {"image": batch, "tokens": batch},
        ),
        (
            PartSpec("backbone", bb_in, ("z_ego",)),
            _Backbone(m.backbone, world, proprio),
            bb_ex,
            bb_axes | {"z_ego": batch},
        ),
        # the ego bank holds at most ego_len * N entries; the world memory is long: the lengths traced are
        # the ones each retrieval mostly sees (the cross-attention picks its form by context length)
        retrieval("ego_retrieval", m.ego_retrieval, min(8, c.ego_len * N)),
        retrieval("world_retrieval", m.world_retrieval, min(512, c.world_capacity)),
        (
            PartSpec("denoiser", dn_in, ("eps",)),
            _Denoiser(m.denoiser, goal),
            dn_ex,
            {n: batch for n in dn_in + ("eps",)},
        ),
        (
            PartSpec("sampler", ("c_ego", "c_world", "noise"), ("actions",)),
            _Sampler(m),
            (rand(B, N, d), rand(B, N, d), rand(B, c.chunk_len, c.action_dim)),
            {"c_ego": batch, "c_world": batch, "noise": batch, "actions": batch},
        ),
        (
            PartSpec("sampler_1", ("c_ego", "c_world", "noise"), ("actions",)),
            _Sampler(m),
            (rand(1, N, d), rand(1, N, d), rand(1, c.chunk_len, c.action_dim)),
            {},
        ),
    ]


def _attention(
    g: Any,
    query: Any,
    key: Any,
    value: Any,
    attn_mask: Any = None,
    dropout_p: float = 0.0,
    is_causal: bool = False,
    scale: Any = None,
    enable_gqa: bool = False,
) -> Any:
    """ONNX for `F.scaled_dot_product_attention` as these modules call it (q, k, v [B, h, L, dh], a bool or
    float mask, no dropout, not causal, default scale): scale the queries, MatMul, mask bias, Softmax, MatMul.

    A masked key gets the lowest finite float32 as its bias, so its weight underflows to exactly 0 as with
    -inf; the exporter's own version adds a NaN guard over every attention weight for rows whose keys are
    all masked, and such rows cannot occur here (each retrieval keeps its null key, the backbone its
    visual tokens, the DiT has no mask)."""
    none = lambda v: v is None or v.node().mustBeNone()  # noqa: E731
    if dropout_p != 0.0 or is_causal or enable_gqa or not none(scale):
        raise OnnxExportError("attention with dropout, is_causal, enable_gqa or a scale is not exported")
    last = g.op(
        "Slice",
        g.op("Shape", query),
        g.op("Constant", value_t=torch.tensor([-1])),
        g.op("Constant", value_t=torch.tensor([2**62])),
    )
    inv_sqrt = g.op("Div", g.op("Constant", value_t=torch.tensor([1.0])), g.op("Sqrt", g.op("Cast", last, to_i=1)))
    # the scale on the queries [.., L, dh], not on the scores [.., L, Lk]: fewer elements when Lk > dh
    scores = g.op("MatMul", g.op("Mul", query, inv_sqrt), g.op("Transpose", key, perm_i=[0, 1, 3, 2]))
    if not none(attn_mask):
        if attn_mask.type().scalarType() == "Bool":
            low = torch.tensor(torch.finfo(torch.float32).min)
            attn_mask = g.op(
                "Where", attn_mask, g.op("Constant", value_t=torch.tensor(0.0)), g.op("Constant", value_t=low)
            )
        scores = g.op("Add", scores, attn_mask)
    return g.op("MatMul", g.op("Softmax", scores, axis_i=-1), value)


_attention_symbolic = symbolic_helper.parse_args("v", "v", "v", "v", "f", "b", "v", "b")(_attention)


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


# the nodes int8 covers in each quantized part: the vision encoder's and the backbone's (their transformer blocks);
# the patch projection, the position, time, proprio and keypoint embeddings and the depth head stay float32
_INT8_SCOPES = {
    "perception": ("/vision/", "/backbone/"),
    "perception_mixed": ("/vision/", "/backbone/"),
    "vision": ("/blocks.",),
    "backbone": ("/backbone/",),
}


def _quantize_int8(src: Path, dst: Path, part: str) -> None:
    """Dynamic int8 quantization of the weights of src's MatMul and Gemm nodes in the vision encoder and the
    backbone, into dst (module docstring: Precision)."""
    import logging

    import onnx
    from onnxruntime.quantization import QuantType, quantize_dynamic

    graph = onnx.load(str(src), load_external_data=False).graph
    nodes = [n.name for n in graph.node if n.op_type in ("MatMul", "Gemm") and n.name.startswith(_INT8_SCOPES[part])]
    nodes += [f"{n}_MatMul" for n in nodes]  # the quantizer rewrites a Gemm as MatMul + Add under this name first

    quant_log = logging.getLogger()  # the quantizer advises "pre-processing" on the root logger at WARNING
    level = quant_log.level
    quant_log.setLevel(logging.ERROR)
    try:
        quantize_dynamic(
            str(src),
            str(dst),
            op_types_to_quantize=["MatMul", "Gemm"],
            nodes_to_quantize=nodes,
            weight_type=QuantType.QInt8,
            reduce_range=True,
        )
    finally:
        quant_log.setLevel(level)


def _export_part(
    folder: Path,
    spec: PartSpec,
    module: nn.Module,
    example: tuple[torch.Tensor, ...],
    axes: Any,
    opset: int,
    precision: str = "float32",
) -> dict[str, Any]:
    """Trace one part into folder/<part>.onnx (int8: then quantized, if it is one of INT8_PARTS); its manifest
    entry."""
    path, tmp = folder / spec.file, folder / (spec.file + ".tmp")
    torch.onnx.export(
        module,
        example,
        str(tmp),
        dynamo=False,
        opset_version=opset,
        input_names=list(spec.inputs),
        output_names=list(spec.outputs),
        dynamic_axes=axes,
        do_constant_folding=True,
    )
    quantized = precision == "int8" and spec.name in INT8_PARTS
    if quantized:
        traced, tmp = tmp, folder / (spec.file + ".int8.tmp")
        try:
            _quantize_int8(traced, tmp, spec.name)
        finally:
            traced.unlink(missing_ok=True)
    tmp.replace(path)  # a reader sees a whole file, the old one or this one
    entry: dict[str, Any] = {
        "file": spec.file,
        "precision": "int8" if quantized else "float32",
        "sha256": _sha256(path),
        "inputs": list(spec.inputs),
        "outputs": list(spec.outputs),
    }
    if spec.name in STATIC_BATCH:
        entry["batch"] = STATIC_BATCH[spec.name]
    return entry


def export_onnx(policy: AtlasPolicy, folder: str | Path, opset: int = OPSET, precision: str = "float32") -> Path:
    """Trace the per-step parts of `policy` (on the CPU, in eval mode) into `folder`; returns the folder.
    precision: "float32", or "int8" for int8 GEMM weights in the perception graphs (module docstring)."""
    if precision not in PRECISIONS:
        raise OnnxExportError(f"precision must be one of {list(PRECISIONS)}, got {precision!r}")
    if policy.device.type != "cpu":
        raise OnnxExportError(f"export runs on the CPU; this policy is on {policy.device}")
    if not isinstance(policy.model.denoiser, ActionDenoiser):
        raise OnnxExportError("export traces a torch policy; this one runs its parts elsewhere already")
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    (folder / MANIFEST).unlink(missing_ok=True)  # until the new one is written, the folder is incomplete
    policy.model.eval()
    with torch.no_grad(), warnings.catch_warnings():
        # the tracer records the shape-dependent Python branches as constants on purpose (module docstring)
        warnings.simplefilter("ignore", torch.jit.TracerWarning)
        # and this exporter is the TorchScript one on purpose (module docstring): its deprecation notices go
        warnings.filterwarnings(
            "ignore", message=".*legacy TorchScript-based ONNX export.*", category=DeprecationWarning
        )
        warnings.filterwarnings("ignore", category=DeprecationWarning, module=r"torch\.onnx\.")
        torch.onnx.register_custom_op_symbolic("aten::scaled_dot_product_attention", _attention_symbolic, opset)
        try:
            parts = {
                spec.name: _export_part(folder, spec, module, example, axes, opset, precision)
                for spec, module, example, axes in _graphs(policy)
            }
        finally:
            torch.onnx.unregister_custom_op_symbolic("aten::scaled_dot_product_attention", opset)
    manifest = {
        "format": FORMAT,
        "version": VERSION,
        "checkpoint_id": policy.checkpoint_id,
        "config": policy.config.to_dict(),
        "opset": opset,
        "exporter": f"torch.onnx (TorchScript), torch {torch.__version__.split('+')[0]}",
        # the torch backbone drops trailing text padding before its blocks; the caller does it for the graph
        "trim_text": isinstance(policy.model.backbone, TinyBackbone),
        "precision": precision,
        "parts": parts,
    }
    tmp = folder / (MANIFEST + ".tmp")
    tmp.write_text(json.dumps(manifest, indent=2, sort_keys=True) + "\n")
    tmp.replace(folder / MANIFEST)
    return folder


LOCK = ".export.lock"


def export_once(policy: AtlasPolicy, folder: str | Path, precision: str = "float32") -> Path:
    """`export_onnx` into `folder` unless it already holds a finished export (a manifest), under an exclusive lock
    on `folder/.export.lock`: processes that start together on one host (replicas sharing a cache) export once,
    the others wait for it and then read the same files. Returns the folder."""
    import fcntl

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    with open(folder / LOCK, "a") as lock:
        fcntl.flock(lock.fileno(), fcntl.LOCK_EX)  # released when the file closes, or the process dies
        try:
            if not (folder / MANIFEST).exists():
                export_onnx(policy, folder, precision=precision)
        finally:
            fcntl.flock(lock.fileno(), fcntl.LOCK_UN)
    return folder


def read_manifest(folder: str | Path, verify: bool = True) -> dict[str, Any]:
    """The folder's manifest, checked: format, every part present, and (verify) each file's sha256."""
    folder = Path(folder)
    path = folder / MANIFEST
    if not path.is_file():
        raise OnnxExportError(f"{folder} is not an ONNX export of a policy: no {MANIFEST} (export_onnx writes it last)")
    try:
        manifest = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise OnnxExportError(f"{path}: unreadable manifest: {e}") from e
    if not isinstance(manifest, dict) or manifest.get("format") != FORMAT or manifest.get("version") != VERSION:
        raise OnnxExportError(f"{path}: not a {FORMAT} v{VERSION} manifest")
    parts = manifest.get("parts")
    if not isinstance(parts, dict):
        raise OnnxExportError(f"{path}: no parts")
    if manifest.setdefault("precision", "float32") not in PRECISIONS:  # exports before the field: float32
        raise OnnxExportError(f"{path}: precision {manifest['precision']!r} is none of {list(PRECISIONS)}")
    missing = [p for p in PARTS if p not in parts]
    if missing:
        raise OnnxExportError(f"{path}: parts {missing} missing (an export by an older version: export again)")
    for name in PARTS:
        if parts[name].get("file") != f"{name}.onnx":  # a name in this folder, never a path elsewhere
            raise OnnxExportError(f"{path}: part {name} must be {name}.onnx, not {parts[name].get('file')!r}")
        f = folder / parts[name]["file"]
        if not f.is_file():
            raise OnnxExportError(f"{folder}: {parts[name]['file']} is missing")
        if verify and _sha256(f) != parts[name].get("sha256"):
            raise OnnxExportError(f"{f}: contents differ from the manifest's sha256 (altered or partly written)")
    return manifest


def check_manifest(manifest: dict[str, Any], policy: AtlasPolicy) -> None:
    """Refuse an export traced from another checkpoint, or from the same weights under another config."""
    if manifest.get("checkpoint_id") != policy.checkpoint_id:
        raise OnnxExportError(
            f"this ONNX export is of checkpoint {manifest.get('checkpoint_id')!r}, the policy is"
            f" {policy.checkpoint_id!r}: export this policy's own (export_onnx)"
        )
    own = policy.config.to_dict()
    try:  # an export made before a config field existed traced it at the field's legacy value
        theirs = config_from_json(manifest.get("config", {})).to_dict()
    except ConfigError as exc:
        raise OnnxExportError(f"this ONNX export's config does not read: {exc}") from None
    diff = sorted(k for k in own if theirs.get(k) != own[k])
    if diff:
        raise OnnxExportError(f"this ONNX export was traced under another config (fields {diff[:5]} differ)")


def add_arguments(ap: argparse.ArgumentParser) -> None:
    ap.add_argument("--checkpoint", default=None, help="checkpoint folder (default: the bundled one)")
    ap.add_argument("--out", required=True, help="folder to write the .onnx files and manifest.json to")
    ap.add_argument("--opset", type=int, default=OPSET)
    ap.add_argument(
        "--precision",
        default="float32",
        choices=PRECISIONS,
        help="int8: the perception graphs' MatMul/Gemm weights quantized to int8 (dynamic; faster on the CPU, "
        "perception outputs within ~2%% of float32); the retrievals and the action expert stay float32",
    )


def run(a: argparse.Namespace) -> int:
    from .policy import AtlasPolicy

    policy = AtlasPolicy.from_checkpoint(a.checkpoint) if a.checkpoint else AtlasPolicy.default()
    folder = export_onnx(policy, a.out, a.opset, a.precision)
    print(f"exported checkpoint {policy.checkpoint_id} to {folder} ({a.precision})")
    return 0


def main(argv: Sequence[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description="Export a checkpoint's per-step parts to ONNX.")
    add_arguments(ap)
    raise SystemExit(run(ap.parse_args(argv)))


if __name__ == "__main__":
    main()
