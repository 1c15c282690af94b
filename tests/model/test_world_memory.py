"""Eq. 4-5 and the temporal rules of the persistent world memory."""

import tracemalloc

import numpy as np
import pytest
import torch

from atlasvla.model.world_memory import empty_world_memory, update_world_memory, voxel_centres, voxel_keys

VOX = 0.025


def _update(mem, feats, pts, conf, step, decay=0.9, window=5, naive=False):
    return update_world_memory(
        mem, feats, pts, conf, torch.tensor(step), voxel_size=VOX, decay=decay, window=window, naive=naive
    )


def _as_dict(mem, b=0):
    out = {}
    for c in range(mem.capacity):
        k = int(mem.key[b, c])
        if k >= 0:
            out[k] = (
                mem.feat[b, c].numpy(),
                float(mem.weight[b, c]),
                int(mem.last_seen[b, c]),
                bool(mem.anchored[b, c]),
            )
    return out


def reference_update(ref, feats, pts, conf, step, decay, window):
    """Pure-Python voxel fusion (no capacity pressure): dict key -> [feat, W, last_seen, anchored]."""
    keys, ok = voxel_keys(torch.as_tensor(pts), VOX)
    frame: dict[int, tuple[np.ndarray, float]] = {}
    for i in range(len(feats)):
        w = float(conf[i])
        if w <= 0 or not bool(ok[i]):
            continue
        k = int(keys[i])
        f, s = frame.get(k, (np.zeros_like(feats[i]), 0.0))
        frame[k] = (f + w * feats[i], s + w)
    for k in ref:  # decay every slot: W = lambda W (+ w below)
        ref[k][1] *= decay
    for k, (fsum, w) in frame.items():
        m = fsum / w
        if k in ref:
            f_old, W_old_decayed, _, anch = ref[k]
            W_old = W_old_decayed / decay
            ref[k] = [(W_old * f_old + w * m) / (W_old + w), decay * W_old + w, step, anch]
        else:
            ref[k] = [m, w, step, step == 0]
    for k in list(ref):  # sliding window, first frame anchored
        if not ref[k][3] and step - ref[k][2] >= window:
            del ref[k]
    return ref


def test_fusion_matches_pure_python_reference():
    rng = np.random.default_rng(0)
    mem = empty_world_memory(1, 256, 4)
    ref: dict[int, list] = {}
    for t in range(12):
        P = 20
        pts = rng.uniform(0, 0.1, (P, 3)).astype(np.float32)  # 4x4x4 voxels: many collisions
        feats = rng.normal(size=(P, 4)).astype(np.float32)
        conf = rng.choice([0.0, 0.5, 1.0], P).astype(np.float32)
        mem = _update(
            mem, torch.from_numpy(feats)[None], torch.from_numpy(pts)[None], torch.from_numpy(conf)[None], [t]
        )
        ref = reference_update(ref, feats, pts, conf, t, 0.9, 5)
        got = _as_dict(mem)
        assert set(got) == set(ref), f"step {t}"
        for k in ref:
            np.testing.assert_allclose(got[k][0], ref[k][0], rtol=1e-5, atol=1e-5)
            assert got[k][1] == pytest.approx(ref[k][1], rel=1e-5)
            assert got[k][2] == ref[k][2] and got[k][3] == ref[k][3]


def test_confidence_weighted_running_mean_of_two_observations():
    mem = empty_world_memory(1, 8, 1)
    p = torch.tensor([[[0.01, 0.01, 0.01]]])
    mem = _update(mem, torch.tensor([[[2.0]]]), p, torch.tensor([[1.0]]), [0], decay=0.5)
    mem = _update(mem, torch.tensor([[[5.0]]]), p, torch.tensor([[0.5]]), [1], decay=0.5)
    c = int((mem.key[0] >= 0).nonzero()[0])
    assert mem.feat[0, c, 0].item() == pytest.approx((1 * 2 + 0.5 * 5) / 1.5)  # Eq. 4 with W_{t-1}=1
    assert mem.weight[0, c].item() == pytest.approx(0.5 * 1 + 0.5)  # Eq. 5


def test_tokens_in_one_voxel_aggregate_within_the_frame():
    mem = empty_world_memory(1, 8, 1)
    pts = torch.tensor([[[0.001, 0.001, 0.001], [0.02, 0.02, 0.02]]])  # same voxel
    mem = _update(mem, torch.tensor([[[1.0], [4.0]]]), pts, torch.tensor([[1.0, 3.0]]), [0])
    assert int(mem.num_tokens()) == 1
    c = int((mem.key[0] >= 0).nonzero()[0])
    assert mem.feat[0, c, 0].item() == pytest.approx((1 + 12) / 4)
    assert mem.weight[0, c].item() == pytest.approx(4.0)
    assert torch.allclose(voxel_centres(mem.key[0, c], VOX), torch.tensor([0.0125] * 3))


def test_voxel_seen_only_by_zero_confidence_pixels_gets_no_weight():
    mem = empty_world_memory(1, 8, 2)
    pts = torch.tensor([[[0.0, 0.0, 0.0], [0.5, 0.5, 0.5]]])
    mem = _update(mem, torch.randn(1, 2, 2), pts, torch.tensor([[1.0, 0.0]]), [0])
    keys, _ = voxel_keys(pts[0], VOX)
    assert int(keys[1]) not in _as_dict(mem)
    assert int(mem.num_tokens()) == 1


def test_first_frame_voxels_survive_the_window():
    mem = empty_world_memory(1, 64, 2)
    first = torch.tensor([[[0.0, 0.0, 0.0], [0.1, 0.0, 0.0]]])
    mem = _update(mem, torch.randn(1, 2, 2), first, torch.ones(1, 2), [0], window=3)
    anchored_keys = set(_as_dict(mem))
    for t in range(1, 30):  # the arm looks elsewhere for 10x the window
        pts = torch.tensor([[[1.0 + 0.1 * t, 1.0, 0.0], [1.0 + 0.1 * t, 1.1, 0.0]]])
        mem = _update(mem, torch.randn(1, 2, 2), pts, torch.ones(1, 2), [t], window=3)
    d = _as_dict(mem)
    assert anchored_keys <= set(d) and all(d[k][3] for k in anchored_keys)
    # non-anchored voxels older than the window are gone: 2 anchored + those seen at t = 27, 28, 29
    assert len(d) == 2 + 3 * 2


def test_capacity_is_never_exceeded_over_5000_steps_and_memory_stays_flat():
    C, P = 64, 16
    g = torch.Generator().manual_seed(0)
    mem = empty_world_memory(2, C, 8)
    sizes = None
    tracemalloc.start()
    for t in range(5000):
        pts = torch.rand(2, P, 3, generator=g) * 2.0  # mostly new voxels every step
        mem = _update(mem, torch.randn(2, P, 8, generator=g), pts, torch.rand(2, P, generator=g), [t, t], window=1000)
        n = mem.num_tokens()
        assert (n <= C).all()
        if t == 0:
            anchored = mem.key[mem.anchored].clone()
            assert mem.anchored.sum() > 0
        if t == 100:
            tracemalloc.reset_peak()
            sizes = [x.numel() for x in (mem.key, mem.feat, mem.weight, mem.last_seen, mem.centroid)]
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    assert sizes == [x.numel() for x in (mem.key, mem.feat, mem.weight, mem.last_seen, mem.centroid)]
    assert peak < 5 * 2**20  # Python-side allocations stay bounded (no growing lists)
    assert set(anchored.tolist()) <= set(mem.key[mem.anchored].tolist())  # first frame kept at capacity
    assert (mem.num_tokens() == C).all()


def test_eviction_never_drops_voxels_observed_this_step():
    C = 8
    mem = empty_world_memory(1, C, 1)
    mem = _update(
        mem, torch.zeros(1, 2, 1), torch.tensor([[[5.0, 5, 5], [5.1, 5, 5]]]), torch.ones(1, 2), [0], window=100
    )
    for t in range(1, 4):  # fill up with other voxels
        pts = torch.tensor([[[0.1 * t, 0.0, 0.0], [0.1 * t, 0.2, 0.0], [0.1 * t, 0.4, 0.0]]])
        mem = _update(mem, torch.zeros(1, 3, 1), pts, torch.ones(1, 3), [t], window=100)
    assert int(mem.num_tokens()) == C
    # step 4: re-observe one old voxel and see 10 new ones: capacity holds, re-observed voxel stays
    old = torch.tensor([[[0.1, 0.0, 0.0]]])
    new = torch.stack([torch.tensor([2.0 + 0.1 * i, 0.0, 0.0]) for i in range(10)])[None]
    mem = _update(mem, torch.zeros(1, 11, 1), torch.cat([old, new], 1), torch.ones(1, 11), [4], window=100)
    d = _as_dict(mem)
    k_old = int(voxel_keys(old[0], VOX)[0][0])
    assert len(d) == C and k_old in d and d[k_old][2] == 4
    assert sum(v[3] for v in d.values()) == 2  # anchored ones kept


def test_naive_accumulation_keeps_every_token_without_fusion():
    mem = empty_world_memory(1, 16, 1)
    p = torch.zeros(1, 2, 3)  # both tokens in the same voxel
    for t in range(3):
        mem = _update(mem, torch.ones(1, 2, 1), p, torch.ones(1, 2), [t], naive=True)
    assert int(mem.num_tokens()) == 6


def test_episodes_in_a_batch_do_not_share_voxels():
    mem = empty_world_memory(2, 8, 1)
    p = torch.zeros(2, 1, 3)
    mem = _update(mem, torch.tensor([[[1.0]], [[9.0]]]), p, torch.ones(2, 1), [0, 0])
    assert mem.feat[0][mem.key[0] >= 0].item() == 1.0 and mem.feat[1][mem.key[1] >= 0].item() == 9.0


def test_inactive_episode_is_left_untouched():
    mem = empty_world_memory(2, 8, 1)
    p = torch.zeros(2, 1, 3)
    mem = update_world_memory(
        mem,
        torch.ones(2, 1, 1),
        p,
        torch.ones(2, 1),
        torch.tensor([0, 0]),
        voxel_size=VOX,
        decay=0.5,
        window=5,
        active=torch.tensor([True, False]),
    )
    assert int(mem.num_tokens()[0]) == 1 and int(mem.num_tokens()[1]) == 0


def test_the_update_leaves_its_input_as_it_was_and_passes_gradients_to_old_and_new_features():
    g = torch.Generator().manual_seed(0)
    pts = torch.tensor([[[0.01, 0.01, 0.01], [0.3, 0.0, 0.0], [0.6, 0.0, 0.0]]], dtype=torch.float64)
    mem = _update(
        empty_world_memory(1, 4, 2, dtype=torch.float64),
        torch.randn(1, 3, 2, generator=g, dtype=torch.float64),
        pts,
        torch.ones(1, 3, dtype=torch.float64),
        [0],
    )
    before = {k: v.clone() for k, v in vars(mem).items()}
    pts2 = torch.tensor([[[0.01, 0.01, 0.01], [0.9, 0.0, 0.0]]], dtype=torch.float64)  # one hit, one new

    def fused(old_feat, new_feat):
        m = type(mem)(**{**vars(mem), "feat": old_feat})
        out = _update(m, new_feat, pts2, torch.tensor([[0.5, 1.0]], dtype=torch.float64), [1])
        return out.feat

    old = mem.feat.clone().requires_grad_(True)
    new = torch.randn(1, 2, 2, generator=g, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(fused, (old, new))
    fused(mem.feat, new.detach())
    assert all(torch.equal(before[k], v) for k, v in vars(mem).items())
