"""Transformer building blocks shared by the encoders, the backbone, the retrievals and the DiT."""

from __future__ import annotations

import math

import torch
import torch.nn as nn
import torch.nn.functional as F


class Attention(nn.Module):
    """Multi-head attention; self-attention when `context` is None.

    mask: bool [B, Lk] (True = key may be attended) or None.
    """

    def __init__(self, dim: int, heads: int, context_dim: int | None = None) -> None:
        super().__init__()
        self.heads = heads
        cdim = context_dim or dim
        self.q = nn.Linear(dim, dim)
        self.k = nn.Linear(cdim, dim)
        self.v = nn.Linear(cdim, dim)
        self.out = nn.Linear(dim, dim)

    def forward(
        self, x: torch.Tensor, context: torch.Tensor | None = None, mask: torch.Tensor | None = None
    ) -> torch.Tensor:
        ctx = x if context is None else context
        B, Lq, D = x.shape
        Lk = ctx.shape[1]
        h = self.heads
        q = self.q(x).view(B, Lq, h, D // h).transpose(1, 2)
        k = self.k(ctx).view(B, Lk, h, D // h).transpose(1, 2)
        v = self.v(ctx).view(B, Lk, h, D // h).transpose(1, 2)
        attn_mask = None if mask is None else mask[:, None, None, :]
        y = F.scaled_dot_product_attention(q, k, v, attn_mask=attn_mask)
        return self.out(y.transpose(1, 2).reshape(B, Lq, D))


def absorbed_cross_attention(
    attn: Attention, x: torch.Tensor, ctx: torch.Tensor, mask: torch.Tensor | None = None
) -> torch.Tensor:
    """Exactly `attn(x, ctx, mask)` for few queries over a long context, without projecting the context.

    Per head h: q_h K_h^T = (q_h W_k,h) ctx^T  (the key bias adds a per-query constant: softmax-invariant)
    and softmax . V_h = (softmax . ctx) W_v,h^T + b_v,h  (attention weights sum to one).
    Cost O(Lq * heads * M * D) instead of O(M * D^2): for 4 intent queries over ~1000 world-memory
    tokens that is ~10x less work, and it is what makes batching episodes pay off on a CPU.
    x [B, Lq, D], ctx [B, M, Dc], mask bool [B, M] -> [B, Lq, D].
    """
    B, Lq, D = x.shape
    h, dh = attn.heads, D // attn.heads
    Dc = ctx.shape[-1]
    q = attn.q(x).view(B, Lq, h, dh)
    qk = torch.einsum("blhd,hdc->blhc", q, attn.k.weight.view(h, dh, Dc))  # [B, Lq, h, Dc]
    scores = torch.einsum("blhc,bmc->bhlm", qk, ctx) / math.sqrt(dh)  # [B, h, Lq, M]
    if mask is not None:
        scores = scores.masked_fill(~mask[:, None, None, :], float("-inf"))
    w = scores.softmax(-1)
    pc = torch.einsum("bhlm,bmc->blhc", w, ctx)  # [B, Lq, h, Dc]
    o = torch.einsum("blhc,hdc->blhd", pc, attn.v.weight.view(h, dh, Dc)) + attn.v.bias.view(h, dh)
    return attn.out(o.reshape(B, Lq, D))


def zero_init_mlp(n_in: int, hidden: int, n_out: int, act: nn.Module) -> nn.Sequential:
    """Linear -> act -> Linear whose output layer starts at zero: a path added to a trained network
    that changes nothing until it trains."""
    first, last = nn.Linear(n_in, hidden), nn.Linear(hidden, n_out)
    nn.init.zeros_(last.weight)
    nn.init.zeros_(last.bias)
    return nn.Sequential(first, act, last)


class FeedForward(nn.Module):
    def __init__(self, dim: int, mult: float = 4.0) -> None:
        super().__init__()
        hidden = int(dim * mult)
        self.net = nn.Sequential(nn.Linear(dim, hidden), nn.GELU(approximate="tanh"), nn.Linear(hidden, dim))

    @property
    def output_layer(self) -> nn.Linear:
        """The last projection (hidden -> dim)."""
        layer = self.net[-1]
        assert isinstance(layer, nn.Linear)
        return layer

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)


class EncoderBlock(nn.Module):
    """Pre-norm transformer block: x + SelfAttn(LN x), x + FFN(LN x)."""

    def __init__(self, dim: int, heads: int, mult: float = 4.0) -> None:
        super().__init__()
        self.n1, self.attn = nn.LayerNorm(dim), Attention(dim, heads)
        self.n2, self.ffn = nn.LayerNorm(dim), FeedForward(dim, mult)

    def forward(self, x: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        x = x + self.attn(self.n1(x), mask=mask)
        return x + self.ffn(self.n2(x))


class CrossBlock(nn.Module):
    """Query tokens read a context: x + CrossAttn(LN x, ctx), then x + FFN(LN x); a final AddNorm
    as in Eq. 9's AddNorm(FFN(IntentAttn(.)))."""

    def __init__(self, dim: int, heads: int, mult: float = 4.0) -> None:
        super().__init__()
        self.nq, self.nc, self.attn = nn.LayerNorm(dim), nn.LayerNorm(dim), Attention(dim, heads)
        self.n2, self.ffn = nn.LayerNorm(dim), FeedForward(dim, mult)
        self.norm_out = nn.LayerNorm(dim)

    def forward(self, x: torch.Tensor, ctx: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        q, c = self.nq(x), self.nc(ctx)
        if c.shape[1] > 4 * x.shape[1] * self.attn.heads:  # long context: never project it (same result)
            x = x + absorbed_cross_attention(self.attn, q, c, mask)
        else:
            x = x + self.attn(q, c, mask)
        return self.norm_out(x + self.ffn(self.n2(x)))


def sinusoidal(x: torch.Tensor, dim: int, max_period: float = 10000.0) -> torch.Tensor:
    """Sinusoidal features of a scalar per element: x [...] -> [..., dim]."""
    half = dim // 2
    freqs = torch.exp(-math.log(max_period) * torch.arange(half, dtype=torch.float32, device=x.device) / half)
    args = x.float()[..., None] * freqs
    return torch.cat([torch.cos(args), torch.sin(args)], dim=-1)


def fourier3d(p: torch.Tensor, bands: int, scale: float = 1.0) -> torch.Tensor:
    """NeRF-style Fourier features of 3D points p [..., 3] (metres) -> [..., 3 + 6*bands]."""
    freqs = (2.0 ** torch.arange(bands, dtype=p.dtype, device=p.device)) * math.pi / scale
    a = p[..., None] * freqs  # [..., 3, bands]
    return torch.cat([p, torch.sin(a).flatten(-2), torch.cos(a).flatten(-2)], dim=-1)
