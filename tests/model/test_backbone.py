"""The backbone's last block computes only the intent-query rows (all that Z_ego reads), and gives what the
full last block gives at those rows: with and without autograd, with padded instructions, for both
backbones and both token orders."""

import pytest
import torch

from atlasvla.model.backbone import LlamaBackbone, LlamaLayer, TinyBackbone, build_backbone
from atlasvla.model.config import get_preset
from atlasvla.model.layers import EncoderBlock
from atlasvla.model.tokenizer import ByteTokenizer


def _inputs(cfg, B=3, seed=0):
    g = torch.Generator().manual_seed(seed)
    texts = ["pick up the red cube", "put the bowl on the plate and the cube in the bowl", "open"][:B]
    ids, mask = ByteTokenizer().batch(texts, cfg.max_text_tokens)  # different lengths: padding columns
    d, P, N = cfg.d_model, cfg.tokens_per_frame, cfg.ego_queries
    return dict(
        text_ids=ids,
        text_mask=mask,
        visual=torch.randn(B, P, d, generator=g),
        world=torch.randn(B, P, d, generator=g),
        proprio=torch.randn(B, 1, d, generator=g),
        queries=torch.randn(B, N, d, generator=g),
    )


def _full_last_block(bb):
    """Make `bb`'s last block run over every row and slice the query rows afterwards (the reference)."""
    if isinstance(bb, TinyBackbone):
        blk = bb.blocks[-1]
        blk.forward_last = lambda x, n, mask=None: EncoderBlock.forward(blk, x, mask)[:, -n:]
    else:
        layer = bb.layers[-1]
        layer.forward = lambda x, mask, pos=None, last=None: LlamaLayer.forward(layer, x, mask, pos, None)[:, -last:]


@pytest.mark.parametrize(
    "overrides",
    [
        {},
        {"backbone": "llama2", "backbone_depth": 2, "retrieval_heads": 4},
        {"backbone": "llama2", "backbone_depth": 2, "retrieval_heads": 4, "token_order": "openvla"},
    ],
    ids=["tiny", "llama2", "llama2-openvla-order"],
)
@pytest.mark.parametrize("grad", [False, True], ids=["inference", "training"])
def test_the_last_block_computes_only_the_query_rows_and_matches_the_full_block(overrides, grad):
    cfg = get_preset("tiny", **overrides)
    torch.manual_seed(0)
    bb = build_backbone(cfg)
    ref = build_backbone(cfg)
    ref.load_state_dict(bb.state_dict())
    _full_last_block(ref)
    x = _inputs(cfg)
    with torch.set_grad_enabled(grad):
        z, z_ref = bb(**x), ref(**x)
    assert z.shape == (3, cfg.ego_queries, cfg.d_model)
    assert torch.allclose(z, z_ref, atol=1e-5), float((z - z_ref).abs().max())
    if grad:  # the same gradients reach the inputs and the weights
        g = torch.randn_like(z)
        (z * g).sum().backward()
        (z_ref * g).sum().backward()
        for (n, p), (_, q) in zip(bb.named_parameters(), ref.named_parameters()):
            if p.grad is None:
                assert q.grad is None or not q.grad.any(), n
                continue
            assert torch.allclose(p.grad, q.grad, atol=1e-4), n


def test_the_last_llama_layer_rows_keep_their_rope_positions_and_causal_mask():
    cfg = get_preset("tiny", backbone="llama2", backbone_depth=1, retrieval_heads=4)
    torch.manual_seed(1)
    bb = LlamaBackbone(cfg)
    x = _inputs(cfg, B=2)
    z = bb(**x)
    # moving a query changes its own output and, under the causal mask, only the later queries' outputs
    x2 = dict(x, queries=x["queries"].clone())
    x2["queries"][:, 1] += 1.0
    z2 = bb(**x2)
    assert torch.allclose(z[:, 0], z2[:, 0], atol=1e-6)
    assert not torch.allclose(z[:, 1:], z2[:, 1:], atol=1e-3)
