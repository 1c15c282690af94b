"""Adapters for the `paper` preset's pretrained parts, loaded from LOCAL folders only.

Needs the optional extra `atlasvla[paper]` (transformers). Each folder holds a Hugging Face-layout
`config.json` + `model.safetensors`; the model class is built from the config and the weights are
loaded strictly with safetensors (no hub, no pickle, no remote code).

- vision: `<vision_weights>/dinov2/` (Dinov2Model) and `<vision_weights>/siglip/` (SiglipVisionModel, or
  a full SiglipModel checkpoint whose `vision_model.*` tensors are used): patch tokens concatenated,
  frozen as in the paper.
- depth: `<depth_weights>/` (DepthAnythingForDepthEstimation): depth in metres from a metric checkpoint
  (config.json `depth_estimation_type: "metric"`); a relative one only with a scale (config `depth_scale_m`),
  see `PretrainedDepth`. Confidence: an edge-aware proxy (`edge_confidence`).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Callable

import torch
import torch.nn as nn
import torch.nn.functional as F


class AdapterError(ValueError):
    """A local weight folder is missing, incomplete or does not fit."""


def _load_local(
    folder: Path,
    config_cls: Callable[..., Any],
    model_cls: Callable[[Any], nn.Module],
    *,
    sub_config: str | None = None,
    prefix_keep: str | None = None,
) -> nn.Module:
    """A transformers model class built from `folder`/config.json, weights loaded strictly from
    `folder`/model.safetensors (names mapped through `prefix_keep` when given)."""
    from safetensors.torch import load_file

    cfg_path, w_path = folder / "config.json", folder / "model.safetensors"
    if not cfg_path.is_file() or not w_path.is_file():
        raise AdapterError(f"{folder} needs config.json and model.safetensors")
    raw = json.loads(cfg_path.read_text())
    if sub_config and sub_config in raw:
        raw = raw[sub_config]
    model = model_cls(
        config_cls(**{k: v for k, v in raw.items() if k not in ("architectures", "transformers_version")})
    )
    state = load_file(str(w_path))
    own = model.state_dict()
    if prefix_keep:  # a full checkpoint (e.g. SiglipModel) or a prefixed one: map names onto ours
        renamed = {}
        for k in own:
            for cand in (k, prefix_keep + k, k[len(prefix_keep) :] if k.startswith(prefix_keep) else None):
                if cand is not None and cand in state:
                    renamed[k] = state[cand]
                    break
        state = renamed
    missing = sorted(set(own) - set(state))
    wrong = [k for k in own if k in state and state[k].shape != own[k].shape]
    if missing or wrong:
        raise AdapterError(
            f"weights in {folder} do not fit {model_cls.__name__}: missing {missing[:5]}, wrong shape {wrong[:5]}"
        )
    model.load_state_dict({k: state[k] for k in own}, strict=True)
    return model


class PretrainedDualVision(nn.Module):
    """DINOv2 + SigLIP patch features: img [B, 3, S, S] in [0, 1] -> [B, P, D_dino + D_siglip] (frozen)."""

    dino: Any  # transformers models (untyped)
    siglip: Any
    in_mean: torch.Tensor  # buffers [1, 3, 1, 1]: ImageNet normalisation
    in_std: torch.Tensor

    def __init__(self, folder: str | Path) -> None:
        super().__init__()
        from transformers import Dinov2Config, Dinov2Model, SiglipVisionConfig, SiglipVisionModel

        folder = Path(folder)
        self.dino = _load_local(folder / "dinov2", Dinov2Config, Dinov2Model)
        self.siglip = _load_local(
            folder / "siglip",
            SiglipVisionConfig,
            SiglipVisionModel,
            sub_config="vision_config",
            prefix_keep="vision_model.",
        )
        self.out_dim = self.dino.config.hidden_size + self.siglip.config.hidden_size
        self.requires_grad_(False)
        self.register_buffer("in_mean", torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("in_std", torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1), persistent=False)

    def train(self, mode: bool = True) -> "PretrainedDualVision":
        return super().train(False)  # frozen: always in eval mode

    def forward(self, img: torch.Tensor) -> torch.Tensor:
        d = self.dino(pixel_values=(img - self.in_mean) / self.in_std).last_hidden_state
        d = d[:, 1 + getattr(self.dino.config, "num_register_tokens", 0) :]  # drop CLS (+ registers)
        s = self.siglip(pixel_values=(img - 0.5) / 0.5).last_hidden_state
        if d.shape[1] != s.shape[1]:
            raise AdapterError(f"DINOv2 gives {d.shape[1]} patches but SigLIP {s.shape[1]}: use equal grids")
        return torch.cat([d, s], dim=-1)


EDGE_LOG_DEPTH_SCALE = 0.05  # |log-depth step| to a neighbouring pixel at which edge_confidence is e^-1


def edge_confidence(depth: torch.Tensor, scale: float = EDGE_LOG_DEPTH_SCALE) -> torch.Tensor:
    """Per-pixel confidence of a dense depth map [B, H, W] (metres) from its local discontinuity:
    c = exp(-g / scale), g = the largest |log d(p) - log d(q)| over the 8 neighbours q of p (edge-replicated
    at the border). A pixel on a depth edge, where a monocular estimate smears foreground into background
    and back-projection makes "flying" points, gets a low weight; a smooth surface, even a tilted one, keeps
    ~1 (a table seen at 45 degrees from 0.4 m changes log-depth by ~0.005 per pixel at 224 px: c = 0.9).
    Relative, so the same for any depth scale. Pixels without a positive depth get 0."""
    ok = torch.isfinite(depth) & (depth > 0)
    logd = torch.where(ok, depth, torch.ones_like(depth)).log()[:, None]  # [B, 1, H, W]
    pad = F.pad(logd, (1, 1, 1, 1), mode="replicate")
    H, W = depth.shape[-2:]
    g = torch.zeros_like(logd)
    for dy in (0, 1, 2):
        for dx in (0, 1, 2):
            if (dy, dx) != (1, 1):
                g = torch.maximum(g, (pad[:, :, dy : dy + H, dx : dx + W] - logd).abs())
    return torch.where(ok, torch.exp(-g[:, 0] / scale), torch.zeros_like(depth))


class PretrainedDepth(nn.Module):
    """Depth Anything: img [B, 3, S, S] in [0, 1] -> (depth [B, S, S] metres, confidence [B, S, S] in [0, 1]).

    The checkpoint's config.json says what its head predicts (transformers' DepthAnythingConfig):
    `depth_estimation_type: "metric"` -> metres in [0, max_depth] (sigmoid x max_depth); "relative" (also
    when the field is absent, transformers' default) -> an affine-invariant inverse depth ("disparity",
    ReLU), no unit. A relative checkpoint is refused unless `scale_m` > 0 (config `depth_scale_m`): then
    depth = scale_m / output (the unknown shift taken as 0; output <= 0 gets confidence 0), so scale_m is the
    depth in metres at which the model outputs 1. transformers' model outputs no confidence, so c_t is the
    edge-aware proxy `edge_confidence` of the metric depth.
    """

    net: Any  # a transformers model (untyped)
    in_mean: torch.Tensor  # buffers [1, 3, 1, 1]: ImageNet normalisation
    in_std: torch.Tensor

    def __init__(self, folder: str | Path, scale_m: float = 0.0) -> None:
        super().__init__()
        from transformers import DepthAnythingConfig, DepthAnythingForDepthEstimation

        folder = Path(folder)
        self.metric = _check_metric(folder, scale_m)
        self.scale_m = scale_m
        self.net = _load_local(folder, DepthAnythingConfig, DepthAnythingForDepthEstimation)
        self.requires_grad_(False)
        self.register_buffer("in_mean", torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("in_std", torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1), persistent=False)

    def train(self, mode: bool = True) -> "PretrainedDepth":
        return super().train(False)

    def forward(self, img: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        d = self.net(pixel_values=(img - self.in_mean) / self.in_std).predicted_depth  # [B, h, w]
        if d.shape[-2:] != img.shape[-2:]:
            d = F.interpolate(d[:, None], size=img.shape[-2:], mode="bilinear", align_corners=False)[:, 0]
        if not self.metric:  # relative: inverse depth up to scale -> metres
            d = torch.where(d > 0, self.scale_m / d.clamp_min(1e-6), torch.zeros_like(d))
        return d, edge_confidence(d)


def _check_metric(folder: Path, scale_m: float) -> bool:
    """True for a metric Depth Anything checkpoint in `folder`, False for a relative one given a scale;
    AdapterError for a relative one without a scale, a scale given to a metric one, or an unknown type.
    Fields absent from config.json take transformers' defaults, as loading does (relative, max_depth 1)."""
    from transformers import DepthAnythingConfig

    cfg_path = folder / "config.json"
    if not cfg_path.is_file():
        raise AdapterError(f"{folder} needs config.json and model.safetensors")
    raw = json.loads(cfg_path.read_text())
    kind = raw.get("depth_estimation_type", "relative")
    if kind == "metric":
        max_depth = raw.get("max_depth", DepthAnythingConfig().max_depth)
        if not isinstance(max_depth, (int, float)) or isinstance(max_depth, bool) or max_depth <= 0:
            raise AdapterError(f"{cfg_path}: a metric Depth Anything checkpoint needs max_depth > 0, got {max_depth!r}")
        if scale_m > 0:
            raise AdapterError(
                f"{cfg_path} is a metric checkpoint (depth in metres up to {max_depth}); depth_scale_m is only for "
                "relative ones: set it to 0"
            )
        return True
    if kind != "relative":
        raise AdapterError(f"{cfg_path}: unknown depth_estimation_type {kind!r} (expected 'metric' or 'relative')")
    if scale_m <= 0:
        raise AdapterError(
            f"{cfg_path} is a relative Depth Anything checkpoint (depth_estimation_type "
            f"{raw.get('depth_estimation_type', 'absent')!r}): its output is an inverse depth without a unit, not "
            "metres. Use a metric checkpoint (depth_estimation_type 'metric', max_depth), or set depth_scale_m "
            "(depth = depth_scale_m / output)"
        )
    return False
