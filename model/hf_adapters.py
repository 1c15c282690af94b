"""Adapters for the `paper` preset's pretrained parts, loaded from LOCAL folders only.

Needs the optional extra `atlasvla[paper]` (transformers). Each folder holds a Hugging Face-layout
`config.json` + `model.safetensors`; the model class is built from the config and the weights are
loaded strictly with safetensors (no hub, no pickle, no remote code).

- vision: `<vision_weights>/dinov2/` (Dinov2Model) and `<vision_weights>/siglip/` (SiglipVisionModel, or
  a full SiglipModel checkpoint whose `vision_model.*` tensors are used): patch tokens concatenated,
  frozen as in the paper.
- depth: `<depth_weights>/` (DepthAnythingForDepthEstimation, metric head): depth in metres.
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


class PretrainedDepth(nn.Module):
    """Depth Anything (metric head): img [B, 3, S, S] in [0, 1] -> (depth [B, S, S] metres, confidence)."""

    net: Any  # a transformers model (untyped)
    in_mean: torch.Tensor  # buffers [1, 3, 1, 1]: ImageNet normalisation
    in_std: torch.Tensor

    def __init__(self, folder: str | Path) -> None:
        super().__init__()
        from transformers import DepthAnythingConfig, DepthAnythingForDepthEstimation

        self.net = _load_local(Path(folder), DepthAnythingConfig, DepthAnythingForDepthEstimation)
        self.requires_grad_(False)
        self.register_buffer("in_mean", torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("in_std", torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1), persistent=False)

    def train(self, mode: bool = True) -> "PretrainedDepth":
        return super().train(False)

    def forward(self, img: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        d = self.net(pixel_values=(img - self.in_mean) / self.in_std).predicted_depth  # [B, h, w]
        if d.shape[-2:] != img.shape[-2:]:
            d = F.interpolate(d[:, None], size=img.shape[-2:], mode="bilinear", align_corners=False)[:, 0]
        return d, torch.ones_like(d)  # the estimator gives no confidence: every pixel counts fully
