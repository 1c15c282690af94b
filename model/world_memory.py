"""Persistent world state memory (paper Sec. 3.2, Eq. 4-5, "Temporally").

Per-episode state is explicit data: a fixed-capacity slot table per episode, batched over B episodes.
Every function here is pure (returns a new `WorldMemory`) and vectorized: unique + index_add +
sort/searchsorted, no Python loop over tokens, voxels or episodes. The input memory is never written
(the update writes into one copy of its tensors), so gradients flow through fused features during
teacher-forced training.

Choices the paper leaves open (documented here and in the README):
- Within one frame, tokens falling into one voxel are aggregated by a confidence-weighted mean of
  features; the voxel's frame weight w_t(v) is the sum of their confidences (as TSDF integration
  adds one weight per observation).
- Decay W_t = lambda W_{t-1} + w_t applies to every occupied slot every step (w_t = 0 if unseen).
- Anchored (first-frame) voxels still fuse later observations of the same voxel (a voxel hash keeps
  one slot per voxel) but are exempt from window expiry and capacity eviction.
- Eviction order when full: free slots, then expired, then oldest last_seen, then lowest weight;
  never anchored slots, never slots observed this step. If still no room, the new voxels with the
  lowest weight are dropped, so capacity is never exceeded.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import torch

KEY_BITS = 16  # bits per voxel axis: +-32768 voxels (+-819 m at 0.025 m)
KEY_OFFSET = 1 << (KEY_BITS - 1)
KEY_MASK = (1 << (3 * KEY_BITS)) - 1
BATCH_SHIFT = 3 * KEY_BITS  # combined key = (episode << 48) | voxel key
_KEY_PLACES = torch.tensor([1 << (2 * KEY_BITS), 1 << KEY_BITS, 1], dtype=torch.long)  # i, j, k


@dataclass
class WorldMemory:
    key: torch.Tensor  # int64 [B, C]   packed voxel ijk, -1 = free slot
    feat: torch.Tensor  # float [B, C, D] fused token features M_t(v)
    weight: torch.Tensor  # float [B, C]   cumulative confidence W_t(v)
    last_seen: torch.Tensor  # int64 [B, C]   environment step of the last observation
    centroid: torch.Tensor  # float [B, C, 3] confidence-weighted mean observed point, metres, base frame
    anchored: torch.Tensor  # bool [B, C]    created by the episode's first frame: never evicted

    @property
    def batch_size(self) -> int:
        return self.key.shape[0]

    @property
    def capacity(self) -> int:
        return self.key.shape[1]

    def occupied(self) -> torch.Tensor:
        return self.key >= 0

    def num_tokens(self) -> torch.Tensor:
        return self.occupied().sum(1)

    def detach(self) -> "WorldMemory":
        return WorldMemory(**{f.name: getattr(self, f.name).detach() for f in fields(self)})

    def select(self, idx: torch.Tensor | slice) -> "WorldMemory":
        return WorldMemory(**{f.name: getattr(self, f.name)[idx] for f in fields(self)})

    @staticmethod
    def cat(items: list["WorldMemory"]) -> "WorldMemory":
        return WorldMemory(**{f.name: torch.cat([getattr(m, f.name) for m in items]) for f in fields(WorldMemory)})


def empty_world_memory(
    batch: int, capacity: int, dim: int, *, device: torch.device | str = "cpu", dtype: torch.dtype = torch.float32
) -> WorldMemory:
    return WorldMemory(
        key=torch.full((batch, capacity), -1, dtype=torch.long, device=device),
        feat=torch.zeros(batch, capacity, dim, dtype=dtype, device=device),
        weight=torch.zeros(batch, capacity, dtype=dtype, device=device),
        last_seen=torch.full((batch, capacity), -1, dtype=torch.long, device=device),
        centroid=torch.zeros(batch, capacity, 3, dtype=dtype, device=device),
        anchored=torch.zeros(batch, capacity, dtype=torch.bool, device=device),
    )


def voxel_keys(points: torch.Tensor, voxel_size: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Voxel hashing: points [..., 3] metres -> (key int64 [...], in_range bool [...]).
    key packs (i, j, k) = floor(p / voxel_size) into 3 x 16 bits. A non-finite coordinate fails both range
    comparisons, so it is out of range (its key is that of ijk 0)."""
    ijk = torch.floor(points / voxel_size)
    in_range = ((ijk >= -KEY_OFFSET) & (ijk < KEY_OFFSET)).all(-1)
    q = ijk.nan_to_num(0.0, 0.0, 0.0).clamp_(-KEY_OFFSET, KEY_OFFSET - 1).long() + KEY_OFFSET  # [..., 3] in [0, 2^16)
    key = (q * _KEY_PLACES.to(q.device)).sum(-1)  # the three fields do not overlap: the sum is their bitwise or
    return key, in_range


def voxel_centres(key: torch.Tensor, voxel_size: float) -> torch.Tensor:
    """Inverse of voxel_keys: key int64 [...] -> voxel centre [..., 3] metres."""
    m = (1 << KEY_BITS) - 1
    ijk = torch.stack([(key >> (2 * KEY_BITS)) & m, (key >> KEY_BITS) & m, key & m], -1) - KEY_OFFSET
    return (ijk.to(torch.float32) + 0.5) * voxel_size


def update_world_memory(
    mem: WorldMemory,
    feats: torch.Tensor,  # [B, P, D]  m_hat_t: tokens with spatio-temporal embedding (Eq. 3)
    points: torch.Tensor,  # [B, P, 3]  P_t: base-frame points of the tokens (Eq. 2), metres
    conf: torch.Tensor,  # [B, P]     c_t: depth confidence per token in [0, 1] (Eq. 5: w_t = c_t)
    step: torch.Tensor,  # int64 [B]  environment step t of this frame (0 = first frame: anchored)
    *,
    voxel_size: float,
    decay: float,
    window: int,
    naive: bool = False,
    active: torch.Tensor | None = None,  # bool [B]: episodes that observe this call (others untouched)
) -> WorldMemory:
    """One spatio-temporal world-memory update, Eq. 4-5, for B episodes at once.

    naive=True is the paper's "naive memory accumulation" ablation: every token gets its own slot
    (no voxel fusion, no sliding window), oldest evicted first; the first frame stays anchored.
    """
    B, C = mem.key.shape
    P, D = feats.shape[1], feats.shape[2]
    dev = feats.device
    if active is None:
        active = torch.ones(B, dtype=torch.bool, device=dev)
    bidx = torch.arange(B, device=dev)

    # ---- keys of this frame's tokens ------------------------------------------------------
    if naive:
        tok = torch.arange(P, device=dev)[None, :]
        vkey = (step[:, None].clamp_min(0) * P + tok) | (1 << (BATCH_SHIFT - 1))  # unique per token
        in_range = torch.isfinite(points).all(-1)
    else:
        vkey, in_range = voxel_keys(points, voxel_size)
    w = torch.where(in_range & torch.isfinite(conf), conf, torch.zeros_like(conf)).clamp_min(0)
    w = w * active[:, None].to(w.dtype)
    sel = (w > 0).flatten().nonzero()[:, 0]  # [S] tokens that observe
    comb = ((bidx[:, None] << BATCH_SHIFT) | vkey).flatten().index_select(0, sel)  # [S]
    w_s = w.flatten().index_select(0, sel)  # [S]
    f_s = feats.reshape(B * P, D).index_select(0, sel)  # [S, D]
    p_s = points.reshape(B * P, 3).index_select(0, sel)  # [S, 3]

    # ---- within-frame aggregation: one entry per (episode, voxel) -------------------------
    uniq, inv = torch.unique(comb, return_inverse=True)  # [U], [S]
    U = uniq.shape[0]
    w_u = torch.zeros(U, dtype=w.dtype, device=dev).index_add(0, inv, w_s)  # w_t(v)  [U]
    f_u = torch.zeros(U, D, dtype=feats.dtype, device=dev).index_add(0, inv, w_s[:, None] * f_s) / w_u[:, None]
    p_u = torch.zeros(U, 3, dtype=points.dtype, device=dev).index_add(0, inv, w_s[:, None] * p_s) / w_u[:, None]

    # ---- match against existing slots (sort + searchsorted) --------------------------------
    key_f = mem.key.flatten()  # [B*C]
    occ_f = key_f >= 0
    # per-slot views of the per-episode tensors [B] -> [B*C] (expanded, not gathered)
    act_slot = active[:, None].expand(B, C).reshape(B * C)
    step_slot = step[:, None].expand(B, C).reshape(B * C)
    comb_mem = torch.where(occ_f.view(B, C), (bidx[:, None] << BATCH_SHIFT) | mem.key.clamp_min(0), -1).flatten()
    sorted_mem, order = torch.sort(comb_mem)
    pos = torch.searchsorted(sorted_mem, uniq).clamp_max(B * C - 1)
    found = sorted_mem.index_select(0, pos) == uniq  # [U]
    old, new = found.nonzero()[:, 0], (~found).nonzero()[:, 0]  # [H] voxels already in a slot, [U - H] new ones
    hit = order.index_select(0, pos.index_select(0, old))  # flat slot index [H]

    # ---- Eq. 4-5 for observed voxels; decay for all ----------------------------------------
    # one copy of the features and centroids, written in place below (the input memory stays as it was;
    # autograd tracks the writes into the copy)
    feat_f = mem.feat.reshape(B * C, D).clone()
    cen_f = mem.centroid.reshape(B * C, 3).clone()
    W_prev = mem.weight.flatten()  # W_{t-1}  [B*C]
    lam = torch.where(active, decay, 1.0).to(W_prev.dtype)  # [B]: inactive episodes keep their weights
    weight_f = (mem.weight * lam[:, None]).flatten()  # lambda W_{t-1}
    Wh, wh = W_prev.index_select(0, hit), w_u.index_select(0, old)
    denom = (Wh + wh)[:, None]
    feat_h, cen_h = feat_f.index_select(0, hit), cen_f.index_select(0, hit)  # [H, D], [H, 3]
    feat_f.index_copy_(0, hit, (Wh[:, None] * feat_h + wh[:, None] * f_u.index_select(0, old)) / denom)
    cen_f.index_copy_(0, hit, (Wh[:, None] * cen_h + wh[:, None] * p_u.index_select(0, old)) / denom)
    weight_f = weight_f.index_copy(0, hit, decay * Wh + wh)  # W_t = lambda W_{t-1} + w_t
    last_f = mem.last_seen.flatten().index_copy(0, hit, step_slot.index_select(0, hit))
    anch_f = mem.anchored.flatten()

    # ---- sliding window: forget slots not seen for `window` steps (never anchored) ----------
    if not naive:
        expired = occ_f & ~anch_f & act_slot & ((step_slot - last_f) >= window)
        key_f = key_f.masked_fill(expired, -1)
        weight_f = weight_f.masked_fill(expired, 0.0)
    free_f = key_f < 0

    # ---- insert new voxels into free / evictable slots --------------------------------------
    if new.numel() > 0:
        nb, nk = (uniq.index_select(0, new) >> BATCH_SHIFT), uniq.index_select(0, new) & KEY_MASK  # episode, key
        nw, nf, np_ = w_u.index_select(0, new), f_u.index_select(0, new), p_u.index_select(0, new)
        protected = (~free_f & (anch_f | (last_f == step_slot))) | ~act_slot
        # candidate order per episode: free first, then oldest last_seen, then lowest weight
        big = torch.iinfo(torch.long).max
        rank_key = last_f.masked_fill(free_f, -2).masked_fill_(protected, big).view(B, C)
        idx_w = torch.argsort(weight_f.detach().view(B, C), dim=1, stable=True)
        idx_l = torch.argsort(rank_key.gather(1, idx_w), dim=1, stable=True)
        cand = idx_w.gather(1, idx_l)  # [B, C] slot order
        n_avail = (~protected).view(B, C).sum(1)  # [B]
        # rank new voxels inside their episode by weight, heaviest first
        o = torch.argsort(-nw.detach(), stable=True)
        o = o.index_select(0, torch.argsort(nb.index_select(0, o), stable=True))
        nb_s = nb.index_select(0, o)
        first = torch.searchsorted(nb_s, nb_s)  # start of each episode group
        rank = torch.arange(nb_s.numel(), device=dev) - first
        keep = (rank < n_avail.index_select(0, nb_s)).nonzero()[:, 0]
        o, nb_s, rank = o.index_select(0, keep), nb_s.index_select(0, keep), rank.index_select(0, keep)
        slot = nb_s * C + cand[nb_s, rank]  # flat slot index [N]
        step_n = step.index_select(0, nb_s)
        key_f = key_f.index_copy(0, slot, nk.index_select(0, o))
        feat_f.index_copy_(0, slot, nf.index_select(0, o))
        cen_f.index_copy_(0, slot, np_.index_select(0, o))
        weight_f = weight_f.index_copy(0, slot, nw.index_select(0, o))
        last_f = last_f.index_copy(0, slot, step_n)
        anch_f = anch_f.index_copy(0, slot, step_n == 0)

    return WorldMemory(
        key=key_f.view(B, C),
        feat=feat_f.view(B, C, D),
        weight=weight_f.view(B, C),
        last_seen=last_f.view(B, C),
        centroid=cen_f.view(B, C, 3),
        anchored=anch_f.view(B, C) & (key_f.view(B, C) >= 0),
    )
