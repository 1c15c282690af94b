"""Backbone over [instruction tokens, visual tokens, world-state tokens, proprio token, intent queries]
(Sec. 3.3, Eq. 6): Z_ego = Softmax(Q_ego K^T / sqrt(d)) V, read at the intent-query positions.

`tiny`: a bidirectional pre-norm transformer over byte ids (`tokenizer.ByteTokenizer`).
`paper`: a LLaMA-2-7B-shaped decoder (OpenVLA). Its parameter names follow the Hugging Face LLaMA
layout (`layers.N.self_attn.q_proj.weight`, ...), so a local safetensors folder of LLaMA weights maps
onto it by name with `load_llama_weights`, and OpenVLA's `language_model.model.*` with `openvla.py`.
With config token_order "openvla" it reads OpenVLA's order, the image right after BOS:
[BOS, visual, rest of the text, world, proprio, queries], text padding columns trimmed and RoPE positions
counted over the real tokens only, so an episode's positions do not depend on the other texts of its batch.
"""

from __future__ import annotations

import json
from pathlib import Path

import torch
import torch.nn as nn
import torch.nn.functional as F
from torch.utils.checkpoint import checkpoint

from .config import AtlasConfig
from .layers import EncoderBlock, tracing
from .tokenizer import BOS, EOS, PAD, ByteTokenizer

__all__ = ["BOS", "EOS", "PAD", "text_byte_limit", "tokenize", "build_backbone", "load_llama_weights"]


def text_byte_limit(max_len: int) -> int:
    """How many UTF-8 bytes of a text `tokenize` keeps at max_len tokens (BOS and EOS take two)."""
    return ByteTokenizer.text_limit(max_len)


def tokenize(texts: list[str], max_len: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Byte-level tokenizer: UTF-8 bytes + BOS/EOS, padded -> (ids int64 [B, L], mask bool [B, L])."""
    return ByteTokenizer().batch(texts, max_len)


class TinyBackbone(nn.Module):
    def __init__(self, cfg: AtlasConfig) -> None:
        super().__init__()
        d = cfg.d_model
        self.embed = nn.Embedding(cfg.vocab_size, d)
        self.text_pos = nn.Parameter(torch.randn(1, cfg.max_text_tokens, d) * 0.02)
        self.vis_pos = nn.Parameter(torch.randn(1, cfg.tokens_per_frame, d) * 0.02)
        self.type_emb = nn.Parameter(torch.randn(5, d) * 0.02)  # text, visual, world, proprio, query
        self.blocks = nn.ModuleList(
            [EncoderBlock(d, cfg.backbone_heads, cfg.backbone_ffn_mult) for _ in range(cfg.backbone_depth)]
        )
        self.norm = nn.LayerNorm(d)

    def forward(
        self,
        text_ids: torch.Tensor,
        text_mask: torch.Tensor,
        visual: torch.Tensor,
        world: torch.Tensor | None,
        proprio: torch.Tensor | None,
        queries: torch.Tensor,
    ) -> torch.Tensor:
        """text_ids [B, Lt], visual [B, P, d], world [B, P, d] | None, proprio [B, 1, d] | None,
        queries [B, N, d] -> Z_ego [B, N, d]."""
        B = visual.shape[0]
        n = int(text_mask.sum(1).max())  # drop trailing padding columns (masked anyway)
        text_ids, text_mask = text_ids[:, :n], text_mask[:, :n]
        parts = [
            self.embed(text_ids) + self.text_pos[:, : text_ids.shape[1]] + self.type_emb[0],
            visual + self.vis_pos + self.type_emb[1],
        ]
        masks = [text_mask, torch.ones(B, visual.shape[1], dtype=torch.bool, device=visual.device)]
        if world is not None:
            parts.append(world + self.type_emb[2])
            masks.append(torch.ones(B, world.shape[1], dtype=torch.bool, device=visual.device))
        if proprio is not None:
            parts.append(proprio + self.type_emb[3])
            masks.append(torch.ones(B, 1, dtype=torch.bool, device=visual.device))
        parts.append(queries + self.type_emb[4])
        masks.append(torch.ones(B, queries.shape[1], dtype=torch.bool, device=visual.device))
        x, mask = torch.cat(parts, 1), torch.cat(masks, 1)
        # nothing masked: the attention's unmasked kernel (a traced graph keeps the mask: it must serve any input)
        attn_mask = None if not tracing() and bool(mask.all()) else mask
        *first, last = self.blocks
        for b in first:
            x = b(x, attn_mask)
        # Z_ego is read at the query positions only, so the last block computes just those rows
        assert isinstance(last, EncoderBlock)
        return self.norm(last.forward_last(x, queries.shape[1], attn_mask))


# ---- paper backbone: LLaMA-2 decoder -------------------------------------------------------------


class RMSNorm(nn.Module):
    def __init__(self, dim: int, eps: float = 1e-5) -> None:
        super().__init__()
        self.weight = nn.Parameter(torch.ones(dim))
        self.eps = eps

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """As Hugging Face's LlamaRMSNorm: normalised in float32, cast back to x's dtype, then scaled."""
        h = x.float()
        h = h * torch.rsqrt(h.pow(2).mean(-1, keepdim=True) + self.eps)
        return self.weight * h.to(x.dtype)


def _rope(x: torch.Tensor, pos: torch.Tensor, theta: float = 10000.0) -> torch.Tensor:
    """Rotary embedding of x [B, H, L, d] at positions pos [L] (shared) or [B, L] (per sequence)."""
    d = x.shape[-1]
    inv = 1.0 / theta ** (torch.arange(0, d, 2, device=x.device, dtype=torch.float32) / d)
    ang = pos[..., None].float() * inv  # [L, d/2] or [B, L, d/2]
    if ang.dim() == 3:
        ang = ang[:, None]  # [B, 1, L, d/2]: broadcast over heads
    cos, sin = (torch.cat([f] * 2, -1).to(x.dtype) for f in (ang.cos(), ang.sin()))  # in x.dtype, as HF LLaMA
    x1, x2 = x[..., : d // 2], x[..., d // 2 :]
    return x * cos + torch.cat([-x2, x1], -1) * sin


class LlamaAttention(nn.Module):
    def __init__(self, d: int, heads: int) -> None:
        super().__init__()
        self.h = heads
        self.q_proj, self.k_proj = nn.Linear(d, d, bias=False), nn.Linear(d, d, bias=False)
        self.v_proj, self.o_proj = nn.Linear(d, d, bias=False), nn.Linear(d, d, bias=False)

    def forward(
        self, x: torch.Tensor, mask: torch.Tensor, pos: torch.Tensor | None = None, last: int | None = None
    ) -> torch.Tensor:
        """x [B, L, D] -> [B, L, D]; with `last` = n only the last n rows of that ([B, n, D]): every token
        is a key and a value, only the last n are queries."""
        B, L, D = x.shape
        pos = torch.arange(L, device=x.device) if pos is None else pos
        k, v = (p(x).view(B, L, self.h, D // self.h).transpose(1, 2) for p in (self.k_proj, self.v_proj))
        xq, pos_q, m = x, pos, mask
        if last is not None:
            xq, pos_q, m = x[:, -last:], pos[..., -last:], mask[..., -last:, :]
        q = self.q_proj(xq).view(B, xq.shape[1], self.h, D // self.h).transpose(1, 2)
        q, k = _rope(q, pos_q), _rope(k, pos)
        y = F.scaled_dot_product_attention(q, k, v, attn_mask=m)
        return self.o_proj(y.transpose(1, 2).reshape(B, xq.shape[1], D))


class LlamaMLP(nn.Module):
    def __init__(self, d: int, hidden: int) -> None:
        super().__init__()
        self.gate_proj = nn.Linear(d, hidden, bias=False)
        self.up_proj = nn.Linear(d, hidden, bias=False)
        self.down_proj = nn.Linear(hidden, d, bias=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.down_proj(F.silu(self.gate_proj(x)) * self.up_proj(x))


class LlamaLayer(nn.Module):
    def __init__(self, d: int, heads: int, hidden: int, eps: float = 1e-5) -> None:
        super().__init__()
        self.input_layernorm, self.self_attn = RMSNorm(d, eps), LlamaAttention(d, heads)
        self.post_attention_layernorm, self.mlp = RMSNorm(d, eps), LlamaMLP(d, hidden)

    def forward(
        self, x: torch.Tensor, mask: torch.Tensor, pos: torch.Tensor | None = None, last: int | None = None
    ) -> torch.Tensor:
        """x [B, L, D] -> [B, L, D], or with `last` = n its last n rows [B, n, D] alone (see LlamaAttention)."""
        h = self.self_attn(self.input_layernorm(x), mask, pos, last)
        x = (x if last is None else x[:, -last:]) + h
        return x + self.mlp(self.post_attention_layernorm(x))


class LlamaBackbone(nn.Module):
    """Decoder-only LLaMA-2 (causal). The intent queries come last, so they attend to every token.

    `activation_checkpointing` (set by fine-tuning) recomputes each layer in the backward pass instead of
    keeping its activations."""

    def __init__(self, cfg: AtlasConfig) -> None:
        super().__init__()
        d = cfg.d_model
        hidden = int(round(d * cfg.backbone_ffn_mult))
        eps = cfg.backbone_norm_eps
        self.token_order = cfg.token_order
        self.activation_checkpointing = False
        self.embed_tokens = nn.Embedding(cfg.vocab_size, d)
        self.layers = nn.ModuleList([LlamaLayer(d, cfg.backbone_heads, hidden, eps) for _ in range(cfg.backbone_depth)])
        self.norm = RMSNorm(d, eps)

    def forward(
        self,
        text_ids: torch.Tensor,
        text_mask: torch.Tensor,
        visual: torch.Tensor,
        world: torch.Tensor | None,
        proprio: torch.Tensor | None,
        queries: torch.Tensor,
    ) -> torch.Tensor:
        """As TinyBackbone.forward (text ids [B, Lt] embedded by LLaMA's own table) -> Z_ego [B, N, d]."""
        extra = [p for p in (world, proprio) if p is not None] + [queries]
        pos: torch.Tensor | None = None
        if self.token_order == "openvla":
            n = int(text_mask.sum(1).max())  # drop trailing padding columns (masked anyway)
            text_ids, text_mask = text_ids[:, :n], text_mask[:, :n]
            e = self.embed_tokens(text_ids)
            x = torch.cat([e[:, :1], visual, e[:, 1:]] + extra, 1)
            B, L, _ = x.shape
            ones = torch.ones(B, visual.shape[1], dtype=torch.bool, device=x.device)
            rest = torch.ones(B, L - n - visual.shape[1], dtype=torch.bool, device=x.device)
            pad = torch.cat([text_mask[:, :1], ones, text_mask[:, 1:], rest], 1)
            pos = pad.long().cumsum(1) - 1  # [B, L]: padding columns take no position
        else:
            x = torch.cat([self.embed_tokens(text_ids), visual] + extra, 1)
            B, L, _ = x.shape
            pad = torch.cat([text_mask, torch.ones(B, L - text_mask.shape[1], dtype=torch.bool, device=x.device)], 1)
        causal = torch.ones(L, L, dtype=torch.bool, device=x.device).tril()
        mask = causal[None, None] & pad[:, None, None, :]
        recompute = self.activation_checkpointing and self.training and torch.is_grad_enabled()
        n_q = queries.shape[1]
        for i, layer in enumerate(self.layers):
            # Z_ego is read at the query positions only, so the last layer computes just those rows
            last = n_q if i == len(self.layers) - 1 else None
            if recompute:
                x = checkpoint(layer, x, mask, pos, last, use_reentrant=False)
            else:
                x = layer(x, mask, pos, last)
        return self.norm(x)


def load_llama_weights(module: nn.Module, folder: str | Path) -> None:
    """Load Hugging Face-layout LLaMA weights (`model.safetensors` or sharded with an index JSON)
    from a local folder into `module` by name. Strict: every tensor must be present with its shape."""
    from safetensors.torch import load_file

    folder = Path(folder)
    index = folder / "model.safetensors.index.json"
    files = (
        sorted(set(json.loads(index.read_text())["weight_map"].values())) if index.exists() else ["model.safetensors"]
    )
    state: dict[str, torch.Tensor] = {}
    for f in files:
        for k, v in load_file(str(folder / f)).items():
            if k.startswith("model."):
                state[k[len("model.") :]] = v
    own = module.state_dict()
    missing = sorted(set(own) - set(state))
    bad = [k for k in own if k in state and tuple(state[k].shape) != tuple(own[k].shape)]
    if missing or bad:
        raise ValueError(f"LLaMA weights in {folder} do not fit: missing {missing[:5]}, wrong shape {bad[:5]}")
    module.load_state_dict({k: state[k] for k in own}, strict=True)


def build_backbone(cfg: AtlasConfig) -> nn.Module:
    return TinyBackbone(cfg) if cfg.backbone == "transformer" else LlamaBackbone(cfg)
