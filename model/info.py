"""`atlasvla info`: the resolved config, parameter counts per module and per part, and memory figures.

For the `paper` preset the network is built on the meta device: sizes are counted without
allocating a byte of weights (an `openvla_weights` folder is checked, headers only, and not read).

- `parameters`: per module group (MODULE_GROUPS; `other` holds any module no group names) and in total: the
  groups add up to the total.
- `parts`: the pretrained parts (`vision_towers`, `projector` = vis_proj, `llm` = the backbone) and
  `atlasvla` (everything else: memories, retrieval, DiT, depth head, embeddings, queries), as built.
- `weight_bytes`: the parameters stored in bfloat16 (2 bytes each) and float32.
- `episode_state_bytes`: one episode's per-step state (`AtlasVLA.empty_memory`): the world-memory slot table
  (capacity x backbone width features + key, weight, last_seen, centroid, anchored) and the ego bank (L x N
  entries at the backbone width + times and counts), as created (float32) and with the float tensors in bfloat16.
- `backbone_tokens`: the tokens one backbone pass reads at most (text limit + image + world + proprio + queries).
- `openvla_release` (vision "openvla"): the tensors an OpenVLA checkpoint of these sizes stores, and how many of
  them the loader skips (model/openvla.py).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
from typing import Any

import torch

from .config import backbone_tokens

MODULE_GROUPS = {
    "vision_encoder": ["vision"],
    "depth_head": ["depth_head"],
    "world_state_embedding": ["vis_proj", "e_spatial", "e_temporal"],
    "backbone": ["backbone", "proprio", "q_ego"],
    "keypoints": ["keypoints", "kp_to_queries", "kp_to_cond"],  # config.keypoints > 0 (ours)
    "ego_retrieval": ["ego_retrieval"],
    "world_retrieval": ["world_retrieval"],
    "action_dit": ["denoiser"],
    "subgoal_head": ["subgoal_head"],  # config.subgoal_loss_weight > 0 or subgoal_cond (ours)
    "null_conditions": ["null_ego", "null_world"],
}


def count_parameters(model: torch.nn.Module) -> dict[str, int]:
    """Parameters per MODULE_GROUPS group (a module a config leaves out counts 0), `other` for the direct
    submodules and parameters no group names (0 when every one is named), and `total`."""
    counts = {}
    named = set()
    for group, names in MODULE_GROUPS.items():
        n = 0
        for name in names:
            named.add(name)
            obj = getattr(model, name, None)
            if isinstance(obj, torch.nn.Parameter):
                n += obj.numel()
            elif isinstance(obj, torch.nn.Module):
                n += sum(p.numel() for p in obj.parameters())
        counts[group] = n
    counts["other"] = sum(p.numel() for n, c in model.named_children() if n not in named for p in c.parameters())
    counts["other"] += sum(p.numel() for n, p in model.named_parameters(recurse=False) if n not in named)
    counts["total"] = sum(p.numel() for p in model.parameters())
    return counts


PARTS = {"vision_towers": ("vision",), "projector": ("vis_proj",), "llm": ("backbone",)}


def count_parts(model: torch.nn.Module) -> dict[str, int]:
    """Parameters of the pretrained parts and of AtlasVLA's own modules (`atlasvla`: all the others)."""
    out = {part: sum(p.numel() for n in names for p in getattr(model, n).parameters()) for part, names in PARTS.items()}
    out["atlasvla"] = sum(p.numel() for p in model.parameters()) - sum(out.values())
    return out


def episode_state_bytes(model: torch.nn.Module) -> dict[str, int]:
    """Bytes of one episode's memory state, built on the meta device (nothing allocated)."""
    from .network import AtlasVLA

    assert isinstance(model, AtlasVLA)
    mem = model.empty_memory(1, device="meta")

    def size(tensors: list[torch.Tensor], half: bool) -> int:
        return sum(t.numel() * (2 if half and t.is_floating_point() else t.element_size()) for t in tensors)

    world = [getattr(mem.world, f.name) for f in dataclasses.fields(mem.world)]
    ego = [getattr(mem.ego, f.name) for f in dataclasses.fields(mem.ego)]
    out = {"world": size(world, False), "ego": size(ego, False)}
    out["total"] = out["world"] + out["ego"]
    out["world_bf16"], out["ego_bf16"] = size(world, True), size(ego, True)
    out["total_bf16"] = out["world_bf16"] + out["ego_bf16"]
    return out


def describe(
    preset: str | None = None, checkpoint: str | None = None, ablations: list[str] | None = None
) -> dict[str, Any]:
    """The resolved config and parameter counts of a preset or a checkpoint (with its action statistics)."""
    from .checkpoint import read_config
    from .config import get_preset
    from .network import AtlasVLA

    normalization = None
    if checkpoint:
        cfg, stats = read_config(checkpoint)
        normalization = stats.to_dict()
    else:
        cfg = get_preset(preset or "tiny")
    if ablations:
        cfg = cfg.with_ablations(ablations)
    device = "meta" if cfg.preset != "tiny" else "cpu"
    with torch.device(device):
        model = AtlasVLA(cfg, pretrained=False)
    if cfg.openvla_weights:  # the folder's tensors checked against the model by name and shape, none read
        from .openvla import load_openvla_weights

        load_openvla_weights(model, cfg.openvla_weights, device="meta")
    params = count_parameters(model)
    out: dict[str, Any] = {
        "preset": cfg.preset,
        "config": cfg.to_dict(),
        "ablations": cfg.ablations(),
        "parameters": params,
        "parts": count_parts(model),
        "weight_bytes": {"bfloat16": 2 * params["total"], "float32": 4 * params["total"]},
        "episode_state_bytes": episode_state_bytes(model),
        "counted_on": device,
        "tokens_per_frame": cfg.tokens_per_frame,
        "backbone_tokens": backbone_tokens(cfg),
    }
    if cfg.vision == "openvla":
        from .openvla import PAPER_LLM, LlmSpec, inventory, towers_for

        llm = LlmSpec(
            hidden=cfg.d_model,
            intermediate=int(round(cfg.d_model * cfg.backbone_ffn_mult)),
            layers=cfg.backbone_depth,
            heads=cfg.backbone_heads,
            kv_heads=cfg.backbone_heads,
            vocab=cfg.vocab_size,
            rms_norm_eps=cfg.backbone_norm_eps,
            tie_word_embeddings=PAPER_LLM.tie_word_embeddings,
        )
        inv, unused = inventory(towers_for(cfg), llm)
        out["openvla_release"] = {
            "tensors": len(inv),
            "parameters": sum(math.prod(s) for s in inv.values()),
            "skipped_tensors": len(unused),
            "skipped_parameters": sum(math.prod(inv[k]) for k in unused),
        }
    if checkpoint:
        out["checkpoint"] = str(checkpoint)
        out["normalization"] = normalization
    return out


def add_arguments(p: argparse.ArgumentParser) -> None:
    g = p.add_mutually_exclusive_group()
    g.add_argument("--preset", default=None, help="tiny | paper (default tiny)")
    g.add_argument("--checkpoint", default=None, help="checkpoint folder")
    p.add_argument("--ablate", action="append", default=[], help="ablation switch (repeatable)")
    p.add_argument("--json", action="store_true", help="print JSON")


def run(args: argparse.Namespace) -> int:
    info = describe(args.preset, args.checkpoint, args.ablate)
    if args.json:
        print(json.dumps(info, indent=2))
        return 0
    ablations = info["ablations"] or "none"
    print(f"preset: {info['preset']}   tokens/frame: {info['tokens_per_frame']}   ablations: {ablations}")
    for k, v in info["config"].items():
        print(f"  {k:24s} {v}")
    print("parameters:")
    for k, v in info["parameters"].items():
        print(f"  {k:24s} {v:>15,d}  ({v / 1e6:.2f} M)")
    print("parts:")
    for k, v in info["parts"].items():
        print(f"  {k:24s} {v:>15,d}  ({v / 1e6:.2f} M)")
    w, st = info["weight_bytes"], info["episode_state_bytes"]
    print(f"weights: {w['bfloat16'] / 2**30:.2f} GiB in bfloat16, {w['float32'] / 2**30:.2f} GiB in float32")
    print(
        f"state per episode: world {st['world'] / 2**20:.2f} MiB + ego {st['ego'] / 2**20:.2f} MiB "
        f"(bfloat16 floats: {st['total_bf16'] / 2**20:.2f} MiB)"
    )
    return 0
