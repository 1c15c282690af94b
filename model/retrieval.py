"""Dual-path retrieval (Sec. 3.4).

Eq. 8  C_ego_t   = CrossAttn(Z_ego_t, M_ego_t, M_ego_t)                        (2 layers)
Eq. 9  C_world_t = AddNorm(FFN(IntentAttn(C_ego_t, M_t, M_t)))                (4 layers)

A learned null token is always prepended to the keys, so attention stays defined while a memory is
still empty (no NaN from an all-masked row).
"""

from __future__ import annotations

import torch
import torch.nn as nn

from .layers import CrossBlock


def compact(memory: torch.Tensor, valid: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Move valid entries to the front and cut to the longest episode's count:
    memory [B, M, D], valid [B, M] -> [B, M', D], [B, M'] with M' = max valid count.
    Exact for masked attention (masked keys contribute nothing), and a large saving while the
    2048-slot world memory is only partly filled. Rows are copied whole (index_select), not gathered
    element by element."""
    B, M, D = memory.shape
    n = int(valid.sum(1).max()) if valid.numel() else 0
    if n == M:
        return memory, valid
    order = torch.argsort((~valid).to(torch.int8), dim=1, stable=True)[:, :n]  # valid first, in slot order
    rows = (order + torch.arange(B, device=order.device)[:, None] * M).flatten()  # [B * n] into [B * M]
    return memory.reshape(B * M, D).index_select(0, rows).view(B, n, D), valid.gather(1, order)


class MemoryRetrieval(nn.Module):
    def __init__(self, dim: int, heads: int, layers: int) -> None:
        super().__init__()
        self.null = nn.Parameter(torch.randn(1, 1, dim) * 0.02)
        self.blocks = nn.ModuleList([CrossBlock(dim, heads) for _ in range(layers)])

    def forward(self, queries: torch.Tensor, memory: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
        """queries [B, Nq, D], memory [B, M, D], valid bool [B, M] -> [B, Nq, D]."""
        B = queries.shape[0]
        memory, valid = compact(memory, valid)
        mem = torch.cat([self.null.expand(B, -1, -1), memory], 1)
        mask = torch.cat([torch.ones(B, 1, dtype=torch.bool, device=valid.device), valid], 1)
        x = queries
        for blk in self.blocks:
            x = blk(x, mem, mask)
        return x
