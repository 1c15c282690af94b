"""Memory retrieval (Sec. 3.4) reads only the valid entries: `compact` moves them to the front, in slot order,
and the attention over the compacted memory equals the attention over the whole slot table."""

import torch

from atlasvla.model.retrieval import MemoryRetrieval, compact


def _memory(B: int, M: int = 64, D: int = 16, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    memory = torch.randn(B, M, D, generator=g)
    valid = torch.rand(B, M, generator=g) < torch.linspace(0.1, 0.6, B)[:, None]
    return memory, valid


def test_compact_keeps_each_episodes_valid_entries_in_slot_order_and_pads_to_the_longest():
    for B in (1, 3):
        memory, valid = _memory(B)
        out, ok = compact(memory, valid)
        counts = valid.sum(1)
        assert out.shape == (B, int(counts.max()), 16) and ok.shape == out.shape[:2]
        for b in range(B):
            n = int(counts[b])
            assert torch.equal(out[b, :n], memory[b][valid[b]]) and bool(ok[b, :n].all()) and not bool(ok[b, n:].any())


def test_compact_of_a_full_or_an_empty_memory():
    memory = torch.randn(1, 8, 4)
    full = torch.ones(1, 8, dtype=torch.bool)
    assert compact(memory, full)[0] is memory
    out, ok = compact(memory, torch.zeros(1, 8, dtype=torch.bool))
    assert out.shape == (1, 0, 4) and ok.shape == (1, 0)


def test_retrieval_over_the_compacted_memory_equals_attention_over_every_slot():
    torch.manual_seed(0)
    retrieval = MemoryRetrieval(16, 2, 2).eval()
    for B in (1, 3):
        memory, valid = _memory(B, seed=B)
        queries = torch.randn(B, 4, 16)
        with torch.no_grad():
            got = retrieval(queries, memory, valid)
            # the uncompacted reference: the null token and every slot, the invalid ones masked
            mem = torch.cat([retrieval.null.expand(B, -1, -1), memory], 1)
            mask = torch.cat([torch.ones(B, 1, dtype=torch.bool), valid], 1)
            want = queries
            for blk in retrieval.blocks:
                want = blk(want, mem, mask)
        torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-6)
