"""Vision encoder (patch tokens X_t) and depth estimator (D_t, c_t) for one wrist frame.

`tiny`: a small ViT trained from scratch, and a learned depth head on its tokens that predicts a
(4 x 4 sub-pixel) depth map and confidence per patch.
`paper` (vision "openvla"): OpenVLA-7B's DINOv2 ViT-L/14 (4 registers) and SigLIP so400m/14 towers, features
of their second-to-last block concatenated (256 patches at 224), frozen (`openvla.OpenVLAVision`, loaded from
`openvla_weights`). vision "dinov2_siglip" is the earlier plain-ViT pair (`DualViT`); with `vision_weights` set,
Hugging Face DINOv2 / SigLIP models are loaded from local folders instead (`hf_adapters.PretrainedDualVision`).
All are defined in plain PyTorch so sizes can be counted on the meta device.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
import torch.nn as nn
import torch.nn.functional as F

from .config import AtlasConfig
from .geometry import back_project, patch_centres
from .layers import EncoderBlock, Linear

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


class ViT(nn.Module):
    """Patch embedding + learned positions + pre-norm blocks: img [B,3,S,S] in [0,1] -> [B, P, dim]."""

    mean: torch.Tensor  # buffers [1, 3, 1, 1]: ImageNet normalisation
    std: torch.Tensor

    def __init__(self, image_size: int, patch: int, dim: int, depth: int, heads: int, mult: float = 4.0) -> None:
        super().__init__()
        self.patch = nn.Conv2d(3, dim, kernel_size=patch, stride=patch)
        n = (image_size // patch) ** 2
        self.pos = nn.Parameter(torch.randn(1, n, dim) * 0.02)
        self.blocks = nn.ModuleList([EncoderBlock(dim, heads, mult) for _ in range(depth)])
        self.norm = nn.LayerNorm(dim)
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)

    def forward(self, img: torch.Tensor) -> torch.Tensor:
        pixels = ((img.float() - self.mean) / self.std).to(self.patch.weight.dtype)  # normalised in float32
        x = self.patch(pixels).flatten(2).transpose(1, 2) + self.pos
        for b in self.blocks:
            x = b(x)
        return self.norm(x)


class DualViT(nn.Module):
    """Paper encoder: DINOv2 ViT-L/14 (1024-d, 24 blocks) ++ SigLIP so400m/14 (1152-d, 27 blocks)
    -> [B, 256, 2176] at 224. Frozen in the paper."""

    def __init__(self, image_size: int = 224, patch: int = 14) -> None:
        super().__init__()
        self.dino = ViT(image_size, patch, 1024, 24, 16, 4.0)
        self.siglip = ViT(image_size, patch, 1152, 27, 16, 4304 / 1152)

    def forward(self, img: torch.Tensor) -> torch.Tensor:
        return torch.cat([self.dino(img), self.siglip(img)], dim=-1)


class DepthOutput(NamedTuple):
    """The learned depth head's maps, each [B, g*s, g*s]."""

    depth: torch.Tensor  # metres
    confidence: torch.Tensor  # in (0, 1]: c_t of Eq. 5
    log_error: torch.Tensor | None  # predicted |log-depth error| (confidence="error"), else None


class DepthHead(nn.Module):
    """Learned monocular depth for frames sent without sensor depth.

    tokens [B, P, dim] -> DepthOutput with s = 4 sub-pixels per patch side; patch-level values then come
    from `geometry.patch_depth`. The second output channel is the confidence:
      confidence="error"    the head's prediction e >= 0 (softplus) of its own |log d_hat - log d| there,
                            trained by `depth_confidence_loss`; c = exp(-e / ERROR_SCALE), so a predicted
                            10 % depth error gives c = e^-1 and an exact prediction c = 1 (as sensor depth)
      confidence="sigmoid"  an unsupervised sigmoid (checkpoints with config depth_conf_loss_weight = 0)
    """

    ERROR_SCALE = 0.1  # |log-depth error| at which the confidence is e^-1

    def __init__(self, dim: int, grid: int, sub: int = 4, confidence: str = "error") -> None:
        super().__init__()
        if confidence not in ("error", "sigmoid"):
            raise ValueError(f"confidence must be 'error' or 'sigmoid', got {confidence!r}")
        self.grid, self.sub, self.confidence = grid, sub, confidence
        self.mlp = nn.Sequential(Linear(dim, dim), nn.GELU(), Linear(dim, 2 * sub * sub))

    def forward(self, tokens: torch.Tensor) -> DepthOutput:
        B, P, _ = tokens.shape
        g, s = self.grid, self.sub
        y = self.mlp(tokens).view(B, g, g, 2, s, s).permute(0, 3, 1, 4, 2, 5).reshape(B, 2, g * s, g * s)
        log_depth, second = y[:, 0], y[:, 1]
        depth = torch.exp(log_depth.clamp(-6.0, 3.0)) * 0.5
        if self.confidence == "sigmoid":
            return DepthOutput(depth, torch.sigmoid(second), None)
        log_error = F.softplus(second - 3.0)  # starts near e = 0.05 (c = 0.6) at a zero output
        return DepthOutput(depth, torch.exp(-log_error / self.ERROR_SCALE), log_error)


def depth_confidence_loss(
    log_error: torch.Tensor, depth: torch.Tensor, target: torch.Tensor, valid: torch.Tensor
) -> torch.Tensor:
    """L1 of the predicted |log-depth error| against the actual one, |log d_hat - log d|, detached (the
    loss trains the confidence only, never the depth): its minimiser is the median error given the
    tokens, so the confidence ranks pixels by how wrong their depth is. All maps [B, h, w]; valid bool."""
    if not valid.any():
        return log_error.sum() * 0.0
    actual = (depth.detach().clamp_min(1e-3).log() - target.clamp_min(1e-3).log()).abs()
    return (log_error - actual).abs()[valid].mean()


class SpatialKeypoints3D(nn.Module):
    """3D spatial soft-argmax keypoints (ours, not in the paper; `config.keypoints`).

    A small conv net scores every cell of the frame (stride `stride` pixels) in n channels; a softmax
    over the cells of each channel is an attention map, and its expectation over the cells'
    back-projected 3D points is one keypoint in the base frame: the spatial-softmax keypoint of
    visuomotor policy learning, lifted to 3D with the same depth and T_ex as the world tokens (Eq. 2).
    A from-scratch encoder gets "where is the coloured thing" as a near-linear function of its
    weights instead of having to learn content-selective attention first.

    image [B, 3, S, S] in [0, 1], cell depth [B, S/stride, S/stride] metres, K [B, 3, 3], T_ex [B, 4, 4]
    -> keypoints [B, n, 3] metres, base frame.
    """

    uv: torch.Tensor  # buffer [C, 2]: pixel centres of the cells

    def __init__(self, n: int, image_size: int, stride: int, hidden: int = 16) -> None:
        super().__init__()
        self.stride = stride
        self.net = nn.Sequential(
            nn.Conv2d(4, hidden, 3, padding=1),
            nn.GELU(),
            nn.Conv2d(hidden, hidden, 3, padding=1),
            nn.GELU(),
            nn.Conv2d(hidden, n, 1),
        )
        self.log_temp = nn.Parameter(torch.zeros(n))  # per-channel softmax sharpness
        # a learnable gain of the chroma map added to each channel's logits. Channel 0 starts at 20:
        # from step one it sits on the most saturated pixels (coloured objects on a neutral table),
        # the others start at 0 and learn what to find. It is a prior, trained like every weight.
        gain = torch.zeros(n)
        gain[0] = 20.0
        self.chroma_gain = nn.Parameter(gain)
        self.register_buffer("uv", patch_centres(image_size // stride, stride), persistent=False)  # [C, 2]

    def forward(
        self, image: torch.Tensor, cell_depth: torch.Tensor, K: torch.Tensor, T_ex: torch.Tensor
    ) -> torch.Tensor:
        x = F.avg_pool2d(image, self.stride)  # [B, 3, h, w]
        sat = x.amax(1, keepdim=True) - x.amin(1, keepdim=True)  # chroma: objects vs table
        x = torch.cat([x, sat], 1)  # [B, 4, h, w]
        logits = self.net(x) + self.chroma_gain[None, :, None, None] * sat  # [B, n, h, w]
        logits = logits.flatten(2) * self.log_temp.exp()[None, :, None]  # [B, n, C]
        attn = logits.softmax(-1)
        pts = back_project(self.uv, cell_depth.flatten(1), K, T_ex)  # [B, C, 3]
        return attn @ pts  # [B, n, 3]


def build_vision(cfg: AtlasConfig) -> nn.Module:
    if cfg.vision == "vit":
        return ViT(cfg.image_size, cfg.patch_size, cfg.vision_dim, cfg.vision_depth, cfg.vision_heads)
    if cfg.vision == "openvla":  # OpenVLA's towers: their sizes from `openvla_weights` (checked), else 7B's
        from .openvla import OpenVLAVision, towers_for

        return OpenVLAVision(towers_for(cfg))
    return DualViT(cfg.image_size, cfg.patch_size)


def build_vis_proj(cfg: AtlasConfig) -> nn.Module:
    """X_t [B, P, vision_dim] -> m_t features [B, P, d_model]: OpenVLA's 3-layer GELU projector for
    vision "openvla", else one linear layer."""
    if cfg.vision == "openvla":
        from .openvla import OpenVLAProjector

        return OpenVLAProjector(cfg.vision_dim, cfg.d_model)
    return Linear(cfg.vision_dim, cfg.d_model)
