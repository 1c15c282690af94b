"""Ego-working memory bank (paper Sec. 3.3, Eq. 7): M_ego_t = Cons(M_ego_{t-1} U {Z_ego_t + E_temporal(t)}).

Explicit per-episode data, batched over B episodes, pure and vectorized (no loop over episodes).
Cons(.) merges the temporally adjacent pair of entries that is most similar (cosine similarity of
the flattened N x D entry) when the bank would exceed its length L; the merge is a mean weighted by
how many steps each entry already holds (its merge count), so an entry that summarises 5 steps
outweighs a fresh one. Timestamps merge the same way.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import torch
import torch.nn.functional as F


@dataclass
class EgoBank:
    entries: torch.Tensor  # float [B, L, N, D]  consolidated ego-working tokens
    time: torch.Tensor  # float [B, L]        (count-weighted mean) step of each entry
    count: torch.Tensor  # float [B, L]        steps merged into each entry; 0 = empty slot

    @property
    def length(self) -> int:
        return self.entries.shape[1]

    def filled(self) -> torch.Tensor:
        """int64 [B]: number of filled entries (entries are kept left-packed, in time order)."""
        return (self.count > 0).sum(1)

    def valid(self) -> torch.Tensor:
        return self.count > 0

    def detach(self) -> "EgoBank":
        return EgoBank(**{f.name: getattr(self, f.name).detach() for f in fields(self)})

    def select(self, idx: torch.Tensor | slice) -> "EgoBank":
        return EgoBank(**{f.name: getattr(self, f.name)[idx] for f in fields(self)})

    @staticmethod
    def cat(items: list["EgoBank"]) -> "EgoBank":
        return EgoBank(**{f.name: torch.cat([getattr(m, f.name) for m in items]) for f in fields(EgoBank)})


def empty_ego_bank(
    batch: int,
    length: int,
    queries: int,
    dim: int,
    *,
    device: torch.device | str = "cpu",
    dtype: torch.dtype = torch.float32,
) -> EgoBank:
    return EgoBank(
        entries=torch.zeros(batch, length, queries, dim, dtype=dtype, device=device),
        time=torch.zeros(batch, length, dtype=dtype, device=device),
        count=torch.zeros(batch, length, dtype=dtype, device=device),
    )


def consolidate(bank: EgoBank, z_new: torch.Tensor, step: torch.Tensor, active: torch.Tensor | None = None) -> EgoBank:
    """Eq. 7. z_new [B, N, D] is Z_ego_t + E_temporal(t); step [B] the step t.

    Not full: append at the first empty position. Full: append, then merge the most similar
    adjacent pair among the L+1 entries (count-weighted), keeping L entries in time order.
    Episodes with active=False are returned unchanged.
    """
    B, L = bank.count.shape
    dev = z_new.device
    n = bank.filled()  # [B]
    t_new = step.to(bank.time.dtype)
    pos = torch.arange(L, device=dev)[None, :]  # [1, L]
    full = n >= L  # [B]
    # each path is computed only when some episode takes it (the same values as computing both and selecting)
    any_full, all_full = bool(full.any()), B > 0 and bool(full.all())

    if not all_full:  # -- path 1: room left -> write at position n
        at = pos == n[:, None]  # [B, L]
        app_e = torch.where(at[:, :, None, None], z_new[:, None], bank.entries)
        app_t = torch.where(at, t_new[:, None], bank.time)
        app_c = torch.where(at, torch.ones_like(bank.count), bank.count)

    if any_full:  # -- path 2: full -> L+1 entries, merge the most similar adjacent pair
        ext_e = torch.cat([bank.entries, z_new[:, None]], 1)  # [B, L+1, N, D]
        ext_t = torch.cat([bank.time, t_new[:, None]], 1)  # [B, L+1]
        ext_c = torch.cat([bank.count, torch.ones_like(bank.count[:, :1])], 1)  # [B, L+1]
        unit = F.normalize(ext_e.flatten(2), dim=-1)  # [B, L+1, N*D]
        sim = (unit[:, :-1] * unit[:, 1:]).sum(-1)  # [B, L] pair (j, j+1)
        k = sim.detach().argmax(1)  # [B]
        src = pos + (pos > k[:, None]).long()  # [B, L] source index
        gat_e = ext_e.gather(1, src[:, :, None, None].expand(-1, -1, *ext_e.shape[2:]))
        gat_t, gat_c = ext_t.gather(1, src), ext_c.gather(1, src)
        ck, ck1 = ext_c.gather(1, k[:, None]), ext_c.gather(1, k[:, None] + 1)  # [B, 1]
        ek = ext_e.gather(1, k[:, None, None, None].expand(-1, 1, *ext_e.shape[2:]))[:, 0]
        ek1 = ext_e.gather(1, (k + 1)[:, None, None, None].expand(-1, 1, *ext_e.shape[2:]))[:, 0]
        tk, tk1 = ext_t.gather(1, k[:, None]), ext_t.gather(1, k[:, None] + 1)
        csum = ck + ck1
        merged_e = (ck[:, :, None] * ek + ck1[:, :, None] * ek1) / csum[:, :, None]  # [B, N, D]
        merged_t = (ck * tk + ck1 * tk1) / csum
        is_k = pos == k[:, None]
        full_e = torch.where(is_k[:, :, None, None], merged_e[:, None], gat_e)
        full_t = torch.where(is_k, merged_t, gat_t)
        full_c = torch.where(is_k, csum, gat_c)

    if not any_full:
        e, t, c = app_e, app_t, app_c
    elif all_full:
        e, t, c = full_e, full_t, full_c
    else:
        e = torch.where(full[:, None, None, None], full_e, app_e)
        t = torch.where(full[:, None], full_t, app_t)
        c = torch.where(full[:, None], full_c, app_c)
    if active is None:
        return EgoBank(entries=e, time=t, count=c)
    a = active
    return EgoBank(
        entries=torch.where(a[:, None, None, None], e, bank.entries),
        time=torch.where(a[:, None], t, bank.time),
        count=torch.where(a[:, None], c, bank.count),
    )
