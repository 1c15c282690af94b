"""OpenVLA-7B as published on Hugging Face, loaded from a local folder (config `openvla_weights`).

The folder is the release as downloaded: `config.json` (OpenVLA's PrismaticConfig), `model.safetensors.index.json`
with its shards `model-0000N-of-0000M.safetensors` (or one `model.safetensors`), and the tokenizer files that
`tokenizer.py` reads. Nothing is executed from it (no remote code, no pickle): tensors are read with safetensors.

What is used, under its published name -> ours:

- `vision_backbone.featurizer.*` (timm `vit_large_patch14_reg4_dinov2`: a class token, 4 register tokens,
  LayerScale stored as `ls{1,2}.scale_factor`) and `vision_backbone.fused_featurizer.*` (timm
  `vit_so400m_patch14_siglip_224`: no class token) -> `vision.featurizer.*` / `vision.fused_featurizer.*`
  (`OpenVLAVision`, the same towers in plain PyTorch). Features are the output of each tower's second-to-last
  block without the final norm (timm `get_intermediate_layers(n={depth - 2})`), class and register tokens
  dropped: 256 patch tokens per tower at 224 px, concatenated to [B, 256, 1024 + 1152].
- `projector.fc{1,2,3}` (OpenVLA's "fused-gelu-mlp": fc1 -> GELU -> fc2 -> GELU -> fc3) -> `vis_proj.*`.
- `language_model.model.*` (LLaMA-2: embeddings, decoder layers, final norm) -> `backbone.*`.

Stored but not needed, each checked for its shape and then skipped (`UNUSED` in `inventory`): the LM head
(`language_model.lm_head.weight`: AtlasVLA reads the intent queries' hidden states, it decodes no tokens), each
tower's last block and final norm (features come from the block before), and SigLIP's attention-pooling head
(`attn_pool.*`). Any other stored tensor, any tensor missing or of another shape, and any config field this
loader does not reproduce is refused with an `AdapterError` that names it, before a weight is copied.

Image input (`OpenVLAVision.preprocess`, OpenVLA's "resize-naive" processor): resize to 224 x 224 (bicubic,
antialiased; a no-op for the policy's frames, which preprocess.py brings to 224 already), then per tower DINOv2
with the ImageNet mean / std as the release stores them (rounded to bfloat16) and SigLIP with 0.5 / 0.5, stacked
to OpenVLA's 6-channel `pixel_values`.
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import torch
import torch.nn as nn
import torch.nn.functional as F

from .config import AtlasConfig, backbone_tokens
from .hf_adapters import AdapterError

DINO_ID = "vit_large_patch14_reg4_dinov2.lvd142m"
SIGLIP_ID = "vit_so400m_patch14_siglip_224"
ARCH = "no-align+fused-gelu-mlp"
INDEX = "model.safetensors.index.json"
SINGLE = "model.safetensors"
# An AtlasVLA checkpoint's record of the OpenVLA folder it was built from (`write_record`): the release's
# config.json and tokenizer files and this file (the towers' and the LLM's sizes), no weights: a trained
# checkpoint holds all of those itself and loads without the OpenVLA folder.
RECORD = "layout.json"
TOKENIZER_FILES: tuple[str, ...] = ("tokenizer.json", "tokenizer.model", "tokenizer_config.json")
TOKENIZER_FILES += ("special_tokens_map.json", "added_tokens.json")

# The release's tvf_normalize_params: ImageNet's mean / std rounded to bfloat16 (the converter ran with bf16 as
# the default dtype), which OpenVLA's processor normalises with; SigLIP's 0.5 is exact in bfloat16.
DINO_MEAN = (0.484375, 0.455078125, 0.40625)
DINO_STD = (0.228515625, 0.2236328125, 0.224609375)
SIGLIP_MEAN = (0.5, 0.5, 0.5)
SIGLIP_STD = (0.5, 0.5, 0.5)


@dataclass(frozen=True)
class TowerSpec:
    """One timm ViT as OpenVLA stores it. `depth` counts the stored blocks; the model runs depth - 1."""

    prefix: str  # "featurizer" | "fused_featurizer"
    width: int
    depth: int
    heads: int
    mlp: int
    patch: int
    grid: int  # patches per side: pos_embed holds grid^2 positions (no slots for class / register tokens)
    cls_token: bool
    registers: int
    layer_scale: bool
    attn_pool: bool  # the MAP head (stored, unused)
    mean: tuple[float, float, float]
    std: tuple[float, float, float]

    @property
    def prefix_tokens(self) -> int:
        return int(self.cls_token) + self.registers


# Tower structure per timm id; sizes (width, depth, mlp, patch, grid) are read from the stored shapes.
_TIMM: dict[str, TowerSpec] = {
    DINO_ID: TowerSpec("featurizer", 1024, 24, 16, 4096, 14, 16, True, 4, True, False, DINO_MEAN, DINO_STD),
    SIGLIP_ID: TowerSpec(
        "fused_featurizer", 1152, 27, 16, 4304, 14, 16, False, 0, False, True, SIGLIP_MEAN, SIGLIP_STD
    ),
}
PAPER_TOWERS = (_TIMM[DINO_ID], _TIMM[SIGLIP_ID])


@dataclass(frozen=True)
class LlmSpec:
    """The LLaMA-2 fields of `text_config` (Hugging Face LlamaConfig defaults, i.e. Llama-2-7B, where omitted)."""

    hidden: int = 4096
    intermediate: int = 11008
    layers: int = 32
    heads: int = 32
    kv_heads: int = 32
    vocab: int = 32000
    rms_norm_eps: float = 1e-6
    rope_theta: float = 10000.0
    tie_word_embeddings: bool = False


# OpenVLA-7B's: the published text_config holds only vocab_size 32064 (+ model_type, pad id, dtype); the rest
# are LlamaConfig defaults.
PAPER_LLM = LlmSpec(vocab=32064)


# ---- the towers, timm's layout in plain PyTorch ----------------------------------------------------


class PatchEmbed(nn.Module):
    def __init__(self, patch: int, width: int) -> None:
        super().__init__()
        self.proj = nn.Conv2d(3, width, kernel_size=patch, stride=patch)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.proj(x).flatten(2).transpose(1, 2)  # [B, P, D]


class Attention(nn.Module):
    def __init__(self, width: int, heads: int) -> None:
        super().__init__()
        self.heads = heads
        self.qkv = nn.Linear(width, 3 * width)
        self.proj = nn.Linear(width, width)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        B, N, D = x.shape
        q, k, v = self.qkv(x).reshape(B, N, 3, self.heads, D // self.heads).permute(2, 0, 3, 1, 4)
        y = F.scaled_dot_product_attention(q, k, v)
        return self.proj(y.transpose(1, 2).reshape(B, N, D))


class LayerScale(nn.Module):
    """timm's LayerScale; its `gamma` is stored as `scale_factor` in OpenVLA's release."""

    def __init__(self, width: int) -> None:
        super().__init__()
        self.scale_factor = nn.Parameter(torch.full((width,), 1e-5))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x * self.scale_factor


class Mlp(nn.Module):
    def __init__(self, width: int, hidden: int) -> None:
        super().__init__()
        self.fc1, self.fc2 = nn.Linear(width, hidden), nn.Linear(hidden, width)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(F.gelu(self.fc1(x)))  # exact GELU (timm's default)


class Block(nn.Module):
    def __init__(self, spec: TowerSpec) -> None:
        super().__init__()
        d = spec.width
        self.norm1, self.attn = nn.LayerNorm(d, eps=1e-6), Attention(d, spec.heads)
        self.norm2, self.mlp = nn.LayerNorm(d, eps=1e-6), Mlp(d, spec.mlp)
        self.ls1: nn.Module = LayerScale(d) if spec.layer_scale else nn.Identity()
        self.ls2: nn.Module = LayerScale(d) if spec.layer_scale else nn.Identity()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x + self.ls1(self.attn(self.norm1(x)))
        return x + self.ls2(self.mlp(self.norm2(x)))


class ViTTower(nn.Module):
    """A timm ViT up to its second-to-last block: normalised pixels [B, 3, S, S] -> patch tokens [B, grid^2, D]
    (the output of block depth - 2, prefix tokens dropped, no final norm)."""

    def __init__(self, spec: TowerSpec) -> None:
        super().__init__()
        if spec.depth < 2:
            raise AdapterError(f"the {spec.prefix} tower needs at least 2 blocks (features: the second-to-last)")
        self.spec = spec
        d = spec.width
        if spec.cls_token:
            self.cls_token = nn.Parameter(torch.zeros(1, 1, d))
        if spec.registers:
            self.reg_token = nn.Parameter(torch.zeros(1, spec.registers, d))
        self.pos_embed = nn.Parameter(torch.randn(1, spec.grid**2, d) * 0.02)
        self.patch_embed = PatchEmbed(spec.patch, d)
        self.blocks = nn.ModuleList([Block(spec) for _ in range(spec.depth - 1)])

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.patch_embed(x) + self.pos_embed  # positions on the patches only (timm no_embed_class)
        prefix = [t.expand(x.shape[0], -1, -1) for t in self._prefix()]
        x = torch.cat(prefix + [x], 1) if prefix else x
        for blk in self.blocks:
            x = blk(x)
        return x[:, self.spec.prefix_tokens :]

    def _prefix(self) -> list[torch.Tensor]:
        out: list[torch.Tensor] = []
        if self.spec.cls_token:
            out.append(self.cls_token)
        if self.spec.registers:
            out.append(self.reg_token)
        return out


class OpenVLAVision(nn.Module):
    """OpenVLA's fused vision backbone, frozen: img [B, 3, S, S] in [0, 1] -> [B, 256, D_dino + D_siglip]."""

    mean: torch.Tensor  # buffers [1, 6, 1, 1]: the two towers' normalisation, stacked as in pixel_values
    std: torch.Tensor

    def __init__(self, towers: tuple[TowerSpec, TowerSpec] = PAPER_TOWERS) -> None:
        super().__init__()
        dino, siglip = towers
        if (dino.grid, dino.patch) != (siglip.grid, siglip.patch):
            raise AdapterError(f"the towers' grids differ: {dino.grid}x{dino.patch} and {siglip.grid}x{siglip.patch}")
        self.featurizer = ViTTower(dino)
        self.fused_featurizer = ViTTower(siglip)
        self.input_size = dino.grid * dino.patch
        self.out_dim = dino.width + siglip.width
        self.register_buffer("mean", torch.tensor(dino.mean + siglip.mean).view(1, 6, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(dino.std + siglip.std).view(1, 6, 1, 1), persistent=False)
        self.requires_grad_(False)

    def train(self, mode: bool = True) -> "OpenVLAVision":
        return super().train(False)  # frozen: always in eval mode

    def preprocess(self, img: torch.Tensor) -> torch.Tensor:
        """img [B, 3, H, W] in [0, 1] -> OpenVLA's pixel_values [B, 6, 224, 224] (DINOv2's 3 channels, SigLIP's 3)."""
        if tuple(img.shape[-2:]) != (self.input_size, self.input_size):
            size = (self.input_size, self.input_size)
            img = F.interpolate(img, size=size, mode="bicubic", antialias=True, align_corners=False).clamp(0, 1)
        return (img.repeat(1, 2, 1, 1) - self.mean) / self.std

    def features(self, pixel_values: torch.Tensor) -> torch.Tensor:
        """pixel_values [B, 6, 224, 224] -> patch features [B, 256, D_dino + D_siglip]."""
        dino, siglip = torch.split(pixel_values, [3, 3], dim=1)
        return torch.cat([self.featurizer(dino), self.fused_featurizer(siglip)], dim=-1)

    def forward(self, img: torch.Tensor) -> torch.Tensor:
        """img [B, 3, S, S] in [0, 1] -> [B, 256, D]: resized and normalised in float32, then the towers in
        their weights' dtype (as OpenVLA's processor output is cast to the model's)."""
        return self.features(self.preprocess(img.float()).to(self.featurizer.pos_embed.dtype))


class OpenVLAProjector(nn.Module):
    """OpenVLA's "fused-gelu-mlp" projector: fc1 (D_v -> 4 D_v) -> GELU -> fc2 (-> d) -> GELU -> fc3 (d -> d)."""

    def __init__(self, vision_dim: int, d: int) -> None:
        super().__init__()
        self.fc1 = nn.Linear(vision_dim, 4 * vision_dim)
        self.fc2 = nn.Linear(4 * vision_dim, d)
        self.fc3 = nn.Linear(d, d)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc3(F.gelu(self.fc2(F.gelu(self.fc1(x)))))


# ---- the published inventory ------------------------------------------------------------------------


def _tower_inventory(s: TowerSpec) -> dict[str, tuple[int, ...]]:
    d, p = s.width, f"vision_backbone.{s.prefix}."
    inv: dict[str, tuple[int, ...]] = {}
    if s.cls_token:
        inv[p + "cls_token"] = (1, 1, d)
    if s.registers:
        inv[p + "reg_token"] = (1, s.registers, d)
    inv[p + "pos_embed"] = (1, s.grid**2, d)
    inv[p + "patch_embed.proj.weight"] = (d, 3, s.patch, s.patch)
    inv[p + "patch_embed.proj.bias"] = (d,)
    for n in range(s.depth):
        b = f"{p}blocks.{n}."
        for norm in ("norm1", "norm2"):
            inv[b + norm + ".weight"] = inv[b + norm + ".bias"] = (d,)
        inv[b + "attn.qkv.weight"], inv[b + "attn.qkv.bias"] = (3 * d, d), (3 * d,)
        inv[b + "attn.proj.weight"], inv[b + "attn.proj.bias"] = (d, d), (d,)
        inv[b + "mlp.fc1.weight"], inv[b + "mlp.fc1.bias"] = (s.mlp, d), (s.mlp,)
        inv[b + "mlp.fc2.weight"], inv[b + "mlp.fc2.bias"] = (d, s.mlp), (d,)
        if s.layer_scale:
            inv[b + "ls1.scale_factor"] = inv[b + "ls2.scale_factor"] = (d,)
    inv[p + "norm.weight"] = inv[p + "norm.bias"] = (d,)
    if s.attn_pool:
        a = p + "attn_pool."
        inv[a + "latent"] = (1, 1, d)
        inv[a + "q.weight"], inv[a + "q.bias"] = (d, d), (d,)
        inv[a + "kv.weight"], inv[a + "kv.bias"] = (2 * d, d), (2 * d,)
        inv[a + "proj.weight"], inv[a + "proj.bias"] = (d, d), (d,)
        inv[a + "norm.weight"] = inv[a + "norm.bias"] = (d,)
        inv[a + "mlp.fc1.weight"], inv[a + "mlp.fc1.bias"] = (s.mlp, d), (s.mlp,)
        inv[a + "mlp.fc2.weight"], inv[a + "mlp.fc2.bias"] = (d, s.mlp), (d,)
    return inv


def inventory(
    towers: tuple[TowerSpec, TowerSpec] = PAPER_TOWERS, llm: LlmSpec = PAPER_LLM
) -> tuple[dict[str, tuple[int, ...]], set[str]]:
    """Every tensor an OpenVLA checkpoint of these sizes stores (name -> shape), and the names of those this
    loader does not need (the LM head, each tower's last block and final norm, SigLIP's attention pool)."""
    inv: dict[str, tuple[int, ...]] = {}
    unused: set[str] = set()
    for s in towers:
        t = _tower_inventory(s)
        inv.update(t)
        last = f"vision_backbone.{s.prefix}.blocks.{s.depth - 1}."
        final = (f"vision_backbone.{s.prefix}.norm.", f"vision_backbone.{s.prefix}.attn_pool.")
        unused.update(k for k in t if k.startswith(last) or k.startswith(final))
    dv = sum(s.width for s in towers)
    for i, (n_in, n_out) in enumerate(((dv, 4 * dv), (4 * dv, llm.hidden), (llm.hidden, llm.hidden)), start=1):
        inv[f"projector.fc{i}.weight"], inv[f"projector.fc{i}.bias"] = (n_out, n_in), (n_out,)
    h, m = llm.hidden, "language_model.model."
    inv[m + "embed_tokens.weight"] = (llm.vocab, h)
    kv = h // llm.heads * llm.kv_heads
    for n in range(llm.layers):
        b = f"{m}layers.{n}."
        inv[b + "self_attn.q_proj.weight"], inv[b + "self_attn.o_proj.weight"] = (h, h), (h, h)
        inv[b + "self_attn.k_proj.weight"] = inv[b + "self_attn.v_proj.weight"] = (kv, h)
        inv[b + "mlp.gate_proj.weight"] = inv[b + "mlp.up_proj.weight"] = (llm.intermediate, h)
        inv[b + "mlp.down_proj.weight"] = (h, llm.intermediate)
        inv[b + "input_layernorm.weight"] = inv[b + "post_attention_layernorm.weight"] = (h,)
    inv[m + "norm.weight"] = (h,)
    if not llm.tie_word_embeddings:
        inv["language_model.lm_head.weight"] = (llm.vocab, h)
        unused.add("language_model.lm_head.weight")
    return inv, unused


# name prefixes: published -> AtlasVLA's
RENAMES = (("vision_backbone.", "vision."), ("projector.", "vis_proj."), ("language_model.model.", "backbone."))


def our_name(published: str) -> str:
    for src, dst in RENAMES:
        if published.startswith(src):
            return dst + published[len(src) :]
    raise AdapterError(f"no AtlasVLA parameter takes {published!r}")


# ---- reading a folder ---------------------------------------------------------------------------------


@dataclass(frozen=True)
class OpenVLAFolder:
    """A checked OpenVLA folder: its config, where each tensor is, and the sizes read from it."""

    path: Path
    config: dict[str, Any]
    files: dict[str, str]  # tensor name -> shard file name
    shapes: dict[str, tuple[int, ...]]
    towers: tuple[TowerSpec, TowerSpec]
    llm: LlmSpec
    image_size: int
    max_length: int  # llm_max_length

    def inventory(self) -> tuple[dict[str, tuple[int, ...]], set[str]]:
        return inventory(self.towers, self.llm)


def _need(cond: bool, folder: Path, msg: str) -> None:
    if not cond:
        raise AdapterError(f"{folder}: {msg}")


def _read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise AdapterError(f"{path}: unreadable: {e}") from e


def _shard_headers(folder: Path) -> tuple[dict[str, str], dict[str, tuple[int, ...]]]:
    """(tensor -> shard file, tensor -> shape) from the index and the shards' headers (no tensor data read)."""
    from safetensors import SafetensorError, safe_open

    index = folder / INDEX
    if index.is_file():
        data = _read_json(index)
        _need(isinstance(data, dict) and isinstance(data.get("weight_map"), dict), folder, f"{INDEX} has no weight_map")
        files = {str(k): str(v) for k, v in data["weight_map"].items()}
    elif (folder / SINGLE).is_file():
        files = {}
    else:
        raise AdapterError(f"{folder} has neither {INDEX} nor {SINGLE}")
    shapes: dict[str, tuple[int, ...]] = {}
    in_file: dict[str, str] = {}
    for name in sorted(set(files.values())) or [SINGLE]:
        path = folder / name
        _need("/" not in name and "\\" not in name, folder, f"shard name {name!r} in {INDEX} is not a file name")
        _need(path.is_file(), folder, f"shard {name!r} named in {INDEX} is missing")
        try:
            with safe_open(str(path), framework="pt") as f:
                for k in f.keys():
                    shapes[k] = tuple(int(x) for x in f.get_slice(k).get_shape())
                    in_file[k] = name
        except (SafetensorError, OSError) as e:
            raise AdapterError(f"{path}: unreadable safetensors: {e}") from e
    if files:
        elsewhere = sorted(k for k in files if in_file.get(k) != files[k])
        unlisted = sorted(k for k in in_file if k not in files)
        _need(
            not elsewhere and not unlisted,
            folder,
            f"{INDEX} does not match the shards: listed but not in their shard {elsewhere[:5]}, "
            f"in a shard but not listed {unlisted[:5]}",
        )
    return in_file, shapes


def _tower_spec(timm_id: str, prefix: str, shapes: dict[str, tuple[int, ...]], folder: Path) -> TowerSpec:
    base = _TIMM[timm_id]
    p = f"vision_backbone.{prefix}."
    for k in ("patch_embed.proj.weight", "pos_embed", "blocks.0.mlp.fc1.weight"):
        _need(p + k in shapes, folder, f"missing {p + k}")
    width, _, patch, _ = shapes[p + "patch_embed.proj.weight"]
    positions = shapes[p + "pos_embed"][1]
    grid = math.isqrt(positions)
    _need(grid * grid == positions, folder, f"{p}pos_embed holds {positions} positions, not a square grid")
    blocks = {int(m.group(1)) for k in shapes if (m := re.match(re.escape(p) + r"blocks\.(\d+)\.", k))}
    depth = max(blocks) + 1
    spec = replace(
        base,
        prefix=prefix,
        width=width,
        depth=depth,
        mlp=shapes[p + "blocks.0.mlp.fc1.weight"][0],
        patch=patch,
        grid=grid,
    )
    _need(width % spec.heads == 0, folder, f"the {prefix} width {width} is not divisible by its {spec.heads} heads")
    return spec


def read_folder(folder: str | Path) -> OpenVLAFolder:
    """Check an OpenVLA folder's config and tensor inventory (headers only); AdapterError naming what is wrong."""
    folder = Path(folder)
    _need(folder.is_dir(), folder, "not a folder")
    _need((folder / "config.json").is_file(), folder, "missing config.json")
    cfg = _read_json(folder / "config.json")
    _need(isinstance(cfg, dict), folder, "config.json is not a JSON object")
    expect: dict[str, Any] = {
        "model_type": "openvla",
        "arch_specifier": ARCH,
        "use_fused_vision_backbone": True,
        "timm_model_ids": [DINO_ID, SIGLIP_ID],
        "timm_override_act_layers": [None, None],
        "image_resize_strategy": "resize-naive",
    }
    wrong = {k: cfg.get(k) for k, v in expect.items() if cfg.get(k) != v}
    _need(not wrong, folder, f"config.json is not OpenVLA-7B's layout: {wrong} (expected {expect})")
    sizes = cfg.get("image_sizes")
    _need(
        isinstance(sizes, list) and len(sizes) == 2 and sizes[0] == sizes[1],
        folder,
        f"image_sizes {sizes!r} not square",
    )
    tc = cfg.get("text_config", {})
    _need(isinstance(tc, dict) and tc.get("model_type", "llama") == "llama", folder, "text_config is not LLaMA's")
    llm = LlmSpec(
        hidden=int(tc.get("hidden_size", 4096)),
        intermediate=int(tc.get("intermediate_size", 11008)),
        layers=int(tc.get("num_hidden_layers", 32)),
        heads=int(tc.get("num_attention_heads", 32)),
        kv_heads=int(tc.get("num_key_value_heads") or tc.get("num_attention_heads", 32)),
        vocab=int(tc.get("vocab_size", 32000)),
        rms_norm_eps=float(tc.get("rms_norm_eps", 1e-6)),
        rope_theta=float(tc.get("rope_theta", 10000.0)),
        tie_word_embeddings=bool(tc.get("tie_word_embeddings", False)),
    )
    unsupported = {
        k: tc[k]
        for k, ok in (
            ("hidden_act", "silu"),
            ("rope_scaling", None),
            ("attention_bias", False),
            ("mlp_bias", False),
            ("pretraining_tp", 1),
        )
        if k in tc and tc[k] != ok
    }
    if llm.kv_heads != llm.heads:
        unsupported["num_key_value_heads"] = llm.kv_heads
    if llm.rope_theta != 10000.0:
        unsupported["rope_theta"] = llm.rope_theta
    _need(not unsupported, folder, f"text_config fields this LLaMA-2 backbone does not implement: {unsupported}")
    if (folder / RECORD).is_file() and not (folder / INDEX).is_file() and not (folder / SINGLE).is_file():
        return _read_record(folder, cfg, llm, int(sizes[0]))
    files, shapes = _shard_headers(folder)
    towers = (
        _tower_spec(DINO_ID, "featurizer", shapes, folder),
        _tower_spec(SIGLIP_ID, "fused_featurizer", shapes, folder),
    )
    out = OpenVLAFolder(folder, cfg, files, shapes, towers, llm, int(sizes[0]), int(cfg.get("llm_max_length", 2048)))
    _need(
        towers[0].grid * towers[0].patch == out.image_size,
        folder,
        f"image_sizes {sizes} but the towers take {towers[0].grid} x {towers[0].patch} px",
    )
    inv, _ = out.inventory()
    missing = sorted(set(inv) - set(shapes))
    unexpected = sorted(set(shapes) - set(inv))
    bad = [f"{k}: {shapes[k]} != {inv[k]}" for k in sorted(inv) if k in shapes and shapes[k] != inv[k]]
    if missing or unexpected or bad:
        raise AdapterError(
            f"{folder} does not hold OpenVLA's tensors: missing {missing[:8]}, unexpected {unexpected[:8]}, "
            f"wrong shape {bad[:8]}" + (f" (of {len(missing)}, {len(unexpected)}, {len(bad)})" if len(inv) > 8 else "")
        )
    return out


def _read_record(folder: Path, cfg: dict[str, Any], llm: LlmSpec, image_size: int) -> OpenVLAFolder:
    """A checkpoint's record (`write_record`) as an OpenVLAFolder without weights (files empty)."""
    data = _read_json(folder / RECORD)
    try:
        towers = tuple(TowerSpec(**{**t, "mean": tuple(t["mean"]), "std": tuple(t["std"])}) for t in data["towers"])
        recorded = LlmSpec(**data["llm"])
    except (KeyError, TypeError) as e:
        raise AdapterError(f"{folder / RECORD}: not a record of an OpenVLA layout: {e}") from e
    _need(len(towers) == 2, folder, f"{RECORD} records {len(towers)} towers, not 2")
    _need(recorded == llm, folder, f"{RECORD} records {recorded}, config.json's text_config gives {llm}")
    inv, _ = inventory((towers[0], towers[1]), llm)
    max_length = int(cfg.get("llm_max_length", 2048))
    return OpenVLAFolder(folder, cfg, {}, inv, (towers[0], towers[1]), llm, image_size, max_length)


def write_record(ov: OpenVLAFolder, dst: str | Path) -> Path:
    """Write `ov`'s record into the folder dst: its config.json, its tokenizer files and RECORD (the towers'
    and the LLM's sizes), so that a checkpoint built from it builds and tokenizes without it."""
    import shutil
    from dataclasses import asdict

    dst = Path(dst)
    dst.mkdir(parents=True, exist_ok=True)
    for name in ("config.json",) + TOKENIZER_FILES:
        if (ov.path / name).is_file():
            shutil.copyfile(ov.path / name, dst / name)
    record = {"towers": [asdict(t) for t in ov.towers], "llm": asdict(ov.llm)}
    (dst / RECORD).write_text(json.dumps(record, indent=2) + "\n")
    return dst


def folder_sizes(ov: OpenVLAFolder) -> dict[str, Any]:
    """The config fields an OpenVLA folder fixes (those `check_fits` checks), read from it."""
    llm = ov.llm
    return {
        "image_size": ov.image_size,
        "patch_size": ov.towers[0].patch,
        "vision_dim": sum(t.width for t in ov.towers),
        "d_model": llm.hidden,
        "backbone_depth": llm.layers,
        "backbone_heads": llm.heads,
        "backbone_ffn_mult": llm.intermediate / llm.hidden,
        "vocab_size": llm.vocab,
        "backbone_norm_eps": llm.rms_norm_eps,
    }


def config_for(folder: str | Path, preset: str = "paper", **overrides: Any) -> AtlasConfig:
    """The preset's config for an OpenVLA folder: the sizes the folder fixes (`folder_sizes`) read from it, then
    `overrides` (checked against the folder when the model is built: `check_fits`)."""
    from .config import get_preset

    sizes = folder_sizes(read_folder(folder))
    return get_preset(preset, **{**sizes, **overrides, "openvla_weights": str(folder)})


def check_fits(cfg: AtlasConfig, ov: OpenVLAFolder) -> None:
    """AdapterError listing every config field that disagrees with the folder's model."""
    llm, dv = ov.llm, sum(t.width for t in ov.towers)
    want: dict[str, Any] = {
        "image_size": ov.image_size,
        "patch_size": ov.towers[0].patch,
        "vision_dim": dv,
        "d_model": llm.hidden,
        "backbone_depth": llm.layers,
        "backbone_heads": llm.heads,
        "vocab_size": llm.vocab,
        "backbone_norm_eps": llm.rms_norm_eps,
    }
    wrong = [f"{k} is {getattr(cfg, k)} but the folder has {v}" for k, v in want.items() if getattr(cfg, k) != v]
    if int(round(cfg.d_model * cfg.backbone_ffn_mult)) != llm.intermediate:
        wrong.append(
            f"d_model x backbone_ffn_mult is {cfg.d_model * cfg.backbone_ffn_mult} but the folder has "
            f"intermediate_size {llm.intermediate}"
        )
    if backbone_tokens(cfg) > ov.max_length:
        wrong.append(f"the backbone reads {backbone_tokens(cfg)} tokens but llm_max_length is {ov.max_length}")
    if wrong:
        raise AdapterError(f"the config does not fit the OpenVLA checkpoint in {ov.path}: " + "; ".join(wrong))


def towers_for(cfg: AtlasConfig) -> tuple[TowerSpec, TowerSpec]:
    """The towers `cfg` builds: those of its `openvla_weights` folder (checked to fit), else OpenVLA-7B's."""
    if not cfg.openvla_weights:
        if (cfg.image_size, cfg.patch_size) != (224, 14):
            raise AdapterError(
                f"OpenVLA's towers take 224 px in 14 px patches, not {cfg.image_size} / {cfg.patch_size}"
            )
        return PAPER_TOWERS
    ov = read_folder(cfg.openvla_weights)
    check_fits(cfg, ov)
    return ov.towers


def load_openvla_weights(
    model: nn.Module, folder: str | Path, device: torch.device | str | None = None
) -> dict[str, list[str]]:
    """Load an OpenVLA folder's tensors into an AtlasVLA (`vision`, `vis_proj`, `backbone`), strictly.

    Every published tensor is either loaded or one of the checked-and-skipped `UNUSED` ones, and every
    parameter of those three modules receives one. A parameter on the meta device (`loading.parameters_on_meta`)
    is replaced by the tensor read from its shard straight into that parameter's dtype on `device` (default:
    the CPU): shard by shard, one tensor at a time, never a second copy. A real parameter is copied into, as
    its dtype. Returns {"loaded": AtlasVLA names, "skipped": published names}. A model whose parameters are
    all meta and `device` "meta" (parameter counting) is checked and nothing is read."""
    from .loading import assign
    from .safetensors_io import SafetensorsError, read_header, read_tensors

    ov = read_folder(folder)
    cfg = getattr(model, "cfg", None)
    if isinstance(cfg, AtlasConfig):
        check_fits(cfg, ov)
    if not ov.files and (device is None or torch.device(device).type != "meta"):
        raise AdapterError(f"{ov.path} holds no weights: it is a checkpoint's record of its OpenVLA layout")
    inv, unused = ov.inventory()
    used = {k: our_name(k) for k in inv if k not in unused}
    own = {
        k: v
        for k, v in model.state_dict(keep_vars=True).items()
        if k.split(".")[0] in ("vision", "vis_proj", "backbone")
    }
    not_given = sorted(set(own) - set(used.values()))
    not_taken = sorted(v for v in used.values() if v not in own)
    wrong = [f"{v}: {tuple(own[v].shape)} != {inv[k]}" for k, v in used.items() if v in own and own[v].shape != inv[k]]
    if not_given or not_taken or wrong:
        raise AdapterError(
            f"the model does not match the checkpoint in {ov.path}: parameters it does not give {not_given[:8]}, "
            f"tensors the model has no place for {not_taken[:8]}, wrong shape {wrong[:8]}"
        )
    result = {"loaded": sorted(used.values()), "skipped": sorted(unused)}
    if device is not None and torch.device(device).type == "meta":
        return result
    target = torch.device(device or "cpu")
    by_file: dict[str, dict[str, torch.dtype | None]] = {}
    for k in used:
        by_file.setdefault(ov.files[k], {})[k] = own[used[k]].dtype
    with torch.no_grad():
        for name, wanted in sorted(by_file.items()):
            try:
                header = read_header(ov.path / name)
                for k, t in read_tensors(header, wanted, target):
                    dst = own[used[k]]
                    if dst.is_meta:
                        assign(model, used[k], t)
                    else:
                        dst.copy_(t)
            except SafetensorsError as e:
                raise AdapterError(str(e)) from e
    return result
