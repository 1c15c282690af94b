"""`atlasvla info`: the resolved config and parameter counts per module.

For the `paper` preset the network is built on the meta device: sizes are counted without
allocating a byte of weights.
"""

from __future__ import annotations

import argparse
import json
from typing import Any

import torch

MODULE_GROUPS = {
    "vision_encoder": ["vision"],
    "depth_head": ["depth_head"],
    "world_state_embedding": ["vis_proj", "e_spatial", "e_temporal"],
    "backbone": ["backbone", "proprio", "q_ego"],
    "ego_retrieval": ["ego_retrieval"],
    "world_retrieval": ["world_retrieval"],
    "action_dit": ["denoiser"],
    "null_conditions": ["null_ego", "null_world"],
}


def count_parameters(model: torch.nn.Module) -> dict[str, int]:
    counts = {}
    for group, names in MODULE_GROUPS.items():
        n = 0
        for name in names:
            obj = getattr(model, name)
            n += obj.numel() if isinstance(obj, torch.nn.Parameter) else sum(p.numel() for p in obj.parameters())
        counts[group] = n
    counts["total"] = sum(p.numel() for p in model.parameters())
    return counts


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
        model = AtlasVLA(cfg)
    out: dict[str, Any] = {
        "preset": cfg.preset,
        "config": cfg.to_dict(),
        "ablations": cfg.ablations(),
        "parameters": count_parameters(model),
        "counted_on": device,
        "tokens_per_frame": cfg.tokens_per_frame,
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
    return 0
