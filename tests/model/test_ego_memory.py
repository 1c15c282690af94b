"""Eq. 6-8: intent queries, ego bank consolidation, retrieval over an empty memory."""

import pytest
import torch

from atlasvla.model.ego_memory import consolidate, empty_ego_bank
from atlasvla.model.retrieval import MemoryRetrieval


def test_bank_appends_until_full_in_time_order():
    bank = empty_ego_bank(1, 4, 1, 2)
    for t in range(3):
        bank = consolidate(bank, torch.full((1, 1, 2), float(t)), torch.tensor([t]))
    assert bank.filled().item() == 3
    assert bank.entries[0, :3, 0, 0].tolist() == [0.0, 1.0, 2.0]
    assert bank.count[0].tolist() == [1, 1, 1, 0]


def test_full_bank_merges_the_most_similar_adjacent_pair_weighted_by_counts():
    bank = empty_ego_bank(1, 3, 1, 2)
    e = [torch.tensor([1.0, 0.0]), torch.tensor([0.0, 1.0]), torch.tensor([0.1, 1.0])]
    for t, x in enumerate(e):
        bank = consolidate(bank, x.view(1, 1, 2), torch.tensor([t]))
    # 4th entry far from the last: the most similar adjacent pair is (1, 2)
    bank = consolidate(bank, torch.tensor([[[-1.0, 0.0]]]), torch.tensor([3]))
    assert bank.count[0].tolist() == [1, 2, 1]
    assert torch.allclose(bank.entries[0, 1, 0], torch.tensor([0.05, 1.0]))
    assert bank.time[0].tolist() == pytest.approx([0, 1.5, 3])
    # the merged entry (count 2) now outweighs a new similar one 2:1
    bank = consolidate(bank, torch.tensor([[[-0.9, 0.1]]]), torch.tensor([4]))  # merges with the last
    bank = consolidate(bank, torch.tensor([[[0.0, 1.0]]]), torch.tensor([5]))  # similar to entry 1
    assert bank.count.sum().item() == 6  # every step accounted for


def test_bank_length_is_bounded_and_counts_sum_to_steps():
    torch.manual_seed(0)
    bank = empty_ego_bank(3, 16, 4, 8)
    for t in range(100):
        bank = consolidate(bank, torch.randn(3, 4, 8), torch.full((3,), t))
    assert (bank.filled() == 16).all()
    assert torch.allclose(bank.count.sum(1), torch.full((3,), 100.0))
    assert (bank.time[:, 1:] > bank.time[:, :-1]).all()  # time order kept


def test_retrieval_over_an_empty_memory_is_defined():
    r = MemoryRetrieval(8, 2, 2)
    out = r(torch.randn(2, 4, 8), torch.randn(2, 5, 8), torch.zeros(2, 5, dtype=torch.bool))
    assert torch.isfinite(out).all()


def test_retrieval_ignores_masked_memory_entries():
    torch.manual_seed(0)
    r = MemoryRetrieval(8, 2, 1).eval()
    q, mem = torch.randn(1, 4, 8), torch.randn(1, 5, 8)
    valid = torch.tensor([[True, True, False, False, False]])
    a = r(q, mem, valid)
    mem2 = mem.clone()
    mem2[0, 2:] = 100.0
    assert torch.allclose(a, r(q, mem2, valid))


def test_absorbed_cross_attention_equals_projecting_the_context():
    from atlasvla.model.layers import Attention, absorbed_cross_attention

    torch.manual_seed(0)
    attn = Attention(32, 4)
    q, ctx = torch.randn(3, 4, 32), torch.randn(3, 200, 32)
    mask = torch.rand(3, 200) > 0.3
    mask[:, 0] = True
    ref = attn(q, ctx, mask)
    torch.testing.assert_close(absorbed_cross_attention(attn, q, ctx, mask), ref, atol=1e-5, rtol=1e-4)
    g1 = torch.autograd.grad(absorbed_cross_attention(attn, q, ctx, mask).sum(), attn.k.weight)[0]
    g2 = torch.autograd.grad(attn(q, ctx, mask).sum(), attn.k.weight)[0]
    torch.testing.assert_close(g1, g2, atol=1e-4, rtol=1e-3)
