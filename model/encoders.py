"""Vision encoder (patch tokens X_t) and depth estimator (D_t, c_t) for one wrist frame.

`tiny`: a small ViT trained from scratch, and a learned depth head on its tokens that predicts a
(4 x 4 sub-pixel) depth map and confidence per patch.
`paper`: DINOv2 ViT-L/14 and SigLIP so400m/14 patch features concatenated (256 patches at 224),
frozen. Their architecture is defined here in plain PyTorch so sizes can be counted on the meta
device; with `vision_weights` set, the pretrained models are loaded from local folders instead
(`hf_adapters.PretrainedDualVision`).
"""

from __future__ import annotations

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
        x = self.patch((img - self.mean) / self.std).flatten(2).transpose(1, 2) + self.pos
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


class DepthHead(nn.Module):
    """Learned monocular depth for frames sent without sensor depth.

    tokens [B, P, dim] -> (depth [B, g*s, g*s] metres, confidence [B, g*s, g*s] in (0, 1)) with
    s = 4 sub-pixels per patch side; patch-level values then come from `geometry.patch_depth`.
    """

    def __init__(self, dim: int, grid: int, sub: int = 4) -> None:
        super().__init__()
        self.grid, self.sub = grid, sub
        self.mlp = nn.Sequential(Linear(dim, dim), nn.GELU(), Linear(dim, 2 * sub * sub))

    def forward(self, tokens: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        B, P, _ = tokens.shape
        g, s = self.grid, self.sub
        y = self.mlp(tokens).view(B, g, g, 2, s, s).permute(0, 3, 1, 4, 2, 5).reshape(B, 2, g * s, g * s)
        log_depth, conf_logit = y[:, 0], y[:, 1]
        return torch.exp(log_depth.clamp(-6.0, 3.0)) * 0.5, torch.sigmoid(conf_logit)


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
    return DualViT(cfg.image_size, cfg.patch_size)
