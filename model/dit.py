"""World-ego-guided action DiT: the denoiser eps_theta(a_k, k, C_ego, C_world) (Sec. 3.4, Eq. 10-11).

Each block, in order (decoupled step-wise conditioning):
  self-attention over the chunk's action tokens
  -> ego-context attention   (queries: action tokens, keys/values: C_ego)    task progress
  -> world-context attention (queries: action tokens, keys/values: C_world)  geometric grounding
  -> FFN
each with a residual and LayerNorm (pre-norm placement, a final LayerNorm: stable from scratch).
The cross-attention Q/K/V are initialised normally; only the output projection of each block's
residual branches starts small (scaled init), so the conditioning paths learn from step one.
This module knows nothing about noise schedules: `scheduler.py` owns those.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import cast

import torch
import torch.nn as nn

from .layers import (
    Attention,
    FeedForward,
    FixedContext,
    Linear,
    ProjectedContext,
    gelu_tanh,
    layer_norm,
    multi_head_attention,
    shared_context,
    sinusoidal,
    tracing,
    zero_init_mlp,
)


@dataclass
class BlockContext:
    """What one block's call needs besides the action tokens, fixed over the DDIM steps of a chunk: its
    weights in the layout its matmuls take ([in, out]) and its two cross-attentions folded over their
    contexts (`layers.shared_context`)."""

    qkv: tuple[torch.Tensor, torch.Tensor]  # self-attention Q, K, V side by side: [dim, 3 dim], [3 dim]
    out: torch.Tensor  # self-attention output projection [dim, dim]
    ffn_in: torch.Tensor  # [dim, hidden]
    ffn_out: torch.Tensor  # [hidden, dim]
    ego: FixedContext | ProjectedContext
    world: FixedContext | ProjectedContext | None


@dataclass
class DenoiserContext:
    """Everything of a denoiser call that stays fixed over the DDIM steps of one chunk (`ActionDenoiser.prepare`)."""

    goal: torch.Tensor | None  # [B, 1, dim] goal term added to every action token, or None
    blocks: list[BlockContext]


class DiTBlock(nn.Module):
    def __init__(self, dim: int, heads: int, mult: float, world_cond: bool = True) -> None:
        super().__init__()
        self.n_self, self.self_attn = nn.LayerNorm(dim), Attention(dim, heads)
        self.n_ego, self.ego_attn = nn.LayerNorm(dim), Attention(dim, heads)
        self.world_cond = world_cond
        self.n_world, self.world_attn = nn.LayerNorm(dim), Attention(dim, heads)
        self.n_ffn, self.ffn = nn.LayerNorm(dim), FeedForward(dim, mult)

    def forward(self, x: torch.Tensor, c_ego: torch.Tensor, c_world: torch.Tensor) -> torch.Tensor:
        x = x + self.self_attn(self.n_self(x))
        x = x + self.ego_attn(self.n_ego(x), c_ego)
        if self.world_cond:
            x = x + self.world_attn(self.n_world(x), c_world)
        return x + self.ffn(self.n_ffn(x))

    def context(self, c_ego: torch.Tensor, c_world: torch.Tensor) -> BlockContext:
        """The block's `BlockContext` for the (already projected) contexts [B, N, dim]."""
        world = shared_context(self.world_attn, c_world) if self.world_cond else None
        return BlockContext(
            self.self_attn.qkv_weight_t(),
            self.self_attn.out.weight_t(),
            self.ffn.input_layer.weight_t(),
            self.ffn.output_layer.weight_t(),
            shared_context(self.ego_attn, c_ego),
            world,
        )

    def run(self, x: torch.Tensor, ctx: BlockContext) -> torch.Tensor:
        """`forward` with the context from `context`, written out as tensor ops on x [B, T, dim], which it
        updates in place and returns (a DDIM step is many small ops: module calls and fresh tensors for
        each residual would cost as much as the arithmetic). Under `tracing`, the same ops out of place
        (`run_traced`): an exporter does not follow in-place updates through views."""
        if tracing():
            return self.run_traced(x, ctx)
        B, T, D = x.shape
        r = x.view(B * T, D)  # the residual stream, rows
        h = layer_norm(self.n_self, r)
        y = multi_head_attention(torch.addmm(ctx.qkv[1], h, ctx.qkv[0]).view(B, T, -1), self.self_attn.heads)
        r += torch.addmm(self.self_attn.out.bias, y.view(B * T, D), ctx.out)
        x += ctx.ego(layer_norm(self.n_ego, x))
        if ctx.world is not None:
            x += ctx.world(layer_norm(self.n_world, x))
        u = gelu_tanh(torch.addmm(self.ffn.input_layer.bias, layer_norm(self.n_ffn, r), ctx.ffn_in))
        r += torch.addmm(self.ffn.output_layer.bias, u, ctx.ffn_out)
        return x

    def run_traced(self, x: torch.Tensor, ctx: BlockContext) -> torch.Tensor:
        """`run` without in-place updates: x [B, T, dim] -> a new [B, T, dim]."""
        B, T, D = x.shape
        h = layer_norm(self.n_self, x).reshape(B * T, D)
        y = multi_head_attention(torch.addmm(ctx.qkv[1], h, ctx.qkv[0]).view(B, T, -1), self.self_attn.heads)
        x = x + torch.addmm(self.self_attn.out.bias, y.reshape(B * T, D), ctx.out).view(B, T, D)
        x = x + ctx.ego(layer_norm(self.n_ego, x))
        if ctx.world is not None:
            x = x + ctx.world(layer_norm(self.n_world, x))
        h = layer_norm(self.n_ffn, x).reshape(B * T, D)
        u = gelu_tanh(torch.addmm(self.ffn.input_layer.bias, h, ctx.ffn_in))
        return x + torch.addmm(self.ffn.output_layer.bias, u, ctx.ffn_out).view(B, T, D)


class ActionDenoiser(nn.Module):
    """eps_theta: noisy chunk a_k [B, T, A], step k [B], contexts [B, Ne, Dc], [B, Nw, Dc] -> eps [B, T, A].

    `forward` is one call. A sampler that calls it repeatedly with the same contexts can split it:
    `prepare` (the contexts' projections, keys and values and the goal term, once per chunk),
    `time_embedding` (all DDIM steps at once) and `denoise` (per step); the result is the same.
    """

    def __init__(
        self,
        action_dim: int,
        chunk_len: int,
        context_dim: int,
        dim: int,
        depth: int,
        heads: int,
        mult: float = 4.0,
        world_cond: bool = True,
        goal_dim: int = 0,
    ) -> None:
        super().__init__()
        self.dim = dim
        self.inp = Linear(action_dim, dim)
        self.pos = nn.Parameter(torch.randn(1, chunk_len, dim) * 0.02)
        self.t_mlp = nn.Sequential(Linear(dim, dim), nn.SiLU(), Linear(dim, dim))
        self.ctx_ego = Linear(context_dim, dim)
        self.ctx_world = Linear(context_dim, dim)
        # optional global condition g [B, goal_dim] (config: subgoal_cond); a no-op on a trained denoiser at first
        self.goal = zero_init_mlp(goal_dim, dim, dim, nn.SiLU()) if goal_dim > 0 else None
        blocks = [DiTBlock(dim, heads, mult, world_cond) for _ in range(depth)]
        self.blocks = nn.ModuleList(blocks)
        self.norm = nn.LayerNorm(dim)
        self.out = Linear(dim, action_dim)  # the action decoder
        for b in blocks:  # small residual outputs; Q/K/V keep their normal init
            for m in (b.self_attn.out, b.ego_attn.out, b.world_attn.out, b.ffn.output_layer):
                nn.init.normal_(m.weight, std=0.02 / (2 * depth) ** 0.5)
                nn.init.zeros_(m.bias)

    def goal_term(self, goal: torch.Tensor | None, goal_keep: torch.Tensor | None) -> torch.Tensor | None:
        """The global condition added to every action token [B, 1, dim], or None without one."""
        if self.goal is None or goal is None:
            return None
        g = self.goal(goal.to(self.pos.dtype))  # [B, dim]
        if goal_keep is not None:
            g = g * goal_keep.to(g.dtype)[:, None]
        return g[:, None, :]

    def forward(
        self,
        a_k: torch.Tensor,
        k: torch.Tensor,
        c_ego: torch.Tensor,
        c_world: torch.Tensor,
        goal: torch.Tensor | None = None,
        goal_keep: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """goal [B, goal_dim] (only with goal_dim > 0; None = absent); goal_keep [B] in {0, 1}: 0 drops
        the goal for that sample (condition dropout, and the unconditional branch of guidance)."""
        t_emb = self.t_mlp(sinusoidal(k, self.dim).to(self.pos.dtype))[:, None, :]  # [B, 1, dim]
        x = self.inp(a_k) + self.pos + t_emb  # [B, T, dim]
        g = self.goal_term(goal, goal_keep)
        if g is not None:
            x = x + g
        ce, cw = self.ctx_ego(c_ego), self.ctx_world(c_world)
        for blk in self.blocks:
            x = blk(x, ce, cw)
        return self.out(self.norm(x))

    # ---- the same computation split for a sampler: conditions once per chunk, then each step --------
    def prepare(
        self,
        c_ego: torch.Tensor,
        c_world: torch.Tensor,
        goal: torch.Tensor | None = None,
        goal_keep: torch.Tensor | None = None,
    ) -> DenoiserContext:
        """The parts of a call that depend only on the conditions (arguments as in `forward`)."""
        ce, cw = self.ctx_ego(c_ego), self.ctx_world(c_world)
        return DenoiserContext(self.goal_term(goal, goal_keep), [blk.context(ce, cw) for blk in self._blocks()])

    def _blocks(self) -> list[DiTBlock]:
        return cast(list[DiTBlock], list(self.blocks))

    def time_embedding(self, k: torch.Tensor) -> torch.Tensor:
        """Diffusion steps k [N] -> their embeddings [N, dim]."""
        return self.t_mlp(sinusoidal(k, self.dim).to(self.pos.dtype))

    def denoise(self, a_k: torch.Tensor, t_emb: torch.Tensor, ctx: DenoiserContext) -> torch.Tensor:
        """`forward` from `prepare`'s context: a_k [B, T, A], t_emb [B, dim] (or [1, dim]: one k for all)."""
        x = self.inp(a_k) + self.pos + t_emb[:, None, :]  # [B, T, dim], a fresh tensor the blocks update
        if ctx.goal is not None:
            x += ctx.goal
        for blk, bc in zip(self._blocks(), ctx.blocks):
            x = blk.run(x, bc)
        return self.out(self.norm(x))
