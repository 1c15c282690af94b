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

import torch
import torch.nn as nn

from .layers import Attention, FeedForward, sinusoidal, zero_init_mlp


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


class ActionDenoiser(nn.Module):
    """eps_theta: noisy chunk a_k [B, T, A], step k [B], contexts [B, Ne, Dc], [B, Nw, Dc] -> eps [B, T, A]."""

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
        self.inp = nn.Linear(action_dim, dim)
        self.pos = nn.Parameter(torch.randn(1, chunk_len, dim) * 0.02)
        self.t_mlp = nn.Sequential(nn.Linear(dim, dim), nn.SiLU(), nn.Linear(dim, dim))
        self.ctx_ego = nn.Linear(context_dim, dim)
        self.ctx_world = nn.Linear(context_dim, dim)
        # optional global condition g [B, goal_dim] (config: subgoal_cond); a no-op on a trained denoiser at first
        self.goal = zero_init_mlp(goal_dim, dim, dim, nn.SiLU()) if goal_dim > 0 else None
        blocks = [DiTBlock(dim, heads, mult, world_cond) for _ in range(depth)]
        self.blocks = nn.ModuleList(blocks)
        self.norm = nn.LayerNorm(dim)
        self.out = nn.Linear(dim, action_dim)  # the action decoder
        for b in blocks:  # small residual outputs; Q/K/V keep their normal init
            for m in (b.self_attn.out, b.ego_attn.out, b.world_attn.out, b.ffn.output_layer):
                nn.init.normal_(m.weight, std=0.02 / (2 * depth) ** 0.5)
                nn.init.zeros_(m.bias)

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
        t_emb = self.t_mlp(sinusoidal(k, self.dim))[:, None, :]  # [B, 1, dim]
        x = self.inp(a_k) + self.pos + t_emb  # [B, T, dim]
        if self.goal is not None and goal is not None:
            g = self.goal(goal)  # [B, dim]
            if goal_keep is not None:
                g = g * goal_keep.to(g.dtype)[:, None]
            x = x + g[:, None, :]  # [B, T, dim]
        ce, cw = self.ctx_ego(c_ego), self.ctx_world(c_world)
        for blk in self.blocks:
            x = blk(x, ce, cw)
        return self.out(self.norm(x))
