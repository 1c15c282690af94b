"""A tiny random OpenVLA checkpoint folder in exactly the published layout (FACTS: openvla/openvla-7b), for tests.

Same file names, config.json fields and tensor names as the release; small sizes: DINOv2-reg4 and SigLIP towers
of width 32 / 48 with 3 blocks each (16 heads, as their timm ids say), 224 px in 14 px patches (256 patches),
a 2-layer LLaMA of width 64, and a real byte-fallback BPE tokenizer built here with `tokenizers`
(`<unk>` 0, `<s>` 1, `</s>` 2, `<0x00>`.. at 3.., "▁" 259, `<PAD>` after the vocabulary). The tensor names are
written out here from the release's inventory, independently of `atlasvla.model.openvla`.
"""

from __future__ import annotations

import json
from pathlib import Path

import torch
from safetensors.torch import save_file

DINO_W, SIGLIP_W, DEPTH, GRID, PATCH = 32, 48, 3, 16, 14
DINO_MLP, SIGLIP_MLP = 64, 80
HIDDEN, LAYERS, HEADS, INTER = 64, 2, 4, 96
VOCAB = 384  # the tokenizer's ids + <PAD>, padded to a multiple of 64 (as 32001 -> 32064)
WORDS = ["In", "Out", "▁what", "▁action", "▁should", "▁the", "▁robot", "▁take", "▁to", "▁put", "▁red", "▁cube"]
WORDS += ["▁in", "▁tray", "▁then", "▁green", "▁blue", "▁yellow", "▁and"]


def tower_tensors(prefix: str, width: int, mlp: int, dino: bool) -> dict[str, tuple[int, ...]]:
    p = f"vision_backbone.{prefix}."
    out: dict[str, tuple[int, ...]] = {}
    if dino:
        out[p + "cls_token"] = (1, 1, width)
        out[p + "reg_token"] = (1, 4, width)
    out[p + "pos_embed"] = (1, GRID * GRID, width)
    out[p + "patch_embed.proj.weight"] = (width, 3, PATCH, PATCH)
    out[p + "patch_embed.proj.bias"] = (width,)
    for n in range(DEPTH):
        b = f"{p}blocks.{n}."
        out.update({b + "norm1.weight": (width,), b + "norm1.bias": (width,)})
        out.update({b + "attn.qkv.weight": (3 * width, width), b + "attn.qkv.bias": (3 * width,)})
        out.update({b + "attn.proj.weight": (width, width), b + "attn.proj.bias": (width,)})
        if dino:
            out[b + "ls1.scale_factor"] = (width,)
        out.update({b + "norm2.weight": (width,), b + "norm2.bias": (width,)})
        out.update({b + "mlp.fc1.weight": (mlp, width), b + "mlp.fc1.bias": (mlp,)})
        out.update({b + "mlp.fc2.weight": (width, mlp), b + "mlp.fc2.bias": (width,)})
        if dino:
            out[b + "ls2.scale_factor"] = (width,)
    out.update({p + "norm.weight": (width,), p + "norm.bias": (width,)})
    if not dino:
        a = p + "attn_pool."
        out[a + "latent"] = (1, 1, width)
        out.update({a + "q.weight": (width, width), a + "q.bias": (width,)})
        out.update({a + "kv.weight": (2 * width, width), a + "kv.bias": (2 * width,)})
        out.update({a + "proj.weight": (width, width), a + "proj.bias": (width,)})
        out.update({a + "norm.weight": (width,), a + "norm.bias": (width,)})
        out.update({a + "mlp.fc1.weight": (mlp, width), a + "mlp.fc1.bias": (mlp,)})
        out.update({a + "mlp.fc2.weight": (width, mlp), a + "mlp.fc2.bias": (width,)})
    return out


def published_tensors() -> dict[str, tuple[int, ...]]:
    """Every tensor of the tiny release, in module-registration order (vision, projector, language model)."""
    out = tower_tensors("featurizer", DINO_W, DINO_MLP, True)
    out.update(tower_tensors("fused_featurizer", SIGLIP_W, SIGLIP_MLP, False))
    dv = DINO_W + SIGLIP_W
    out.update({"projector.fc1.weight": (4 * dv, dv), "projector.fc1.bias": (4 * dv,)})
    out.update({"projector.fc2.weight": (HIDDEN, 4 * dv), "projector.fc2.bias": (HIDDEN,)})
    out.update({"projector.fc3.weight": (HIDDEN, HIDDEN), "projector.fc3.bias": (HIDDEN,)})
    m = "language_model.model."
    out[m + "embed_tokens.weight"] = (VOCAB, HIDDEN)
    for n in range(LAYERS):
        b = f"{m}layers.{n}."
        for proj in ("q", "k", "v", "o"):
            out[f"{b}self_attn.{proj}_proj.weight"] = (HIDDEN, HIDDEN)
        out.update({b + "mlp.gate_proj.weight": (INTER, HIDDEN), b + "mlp.up_proj.weight": (INTER, HIDDEN)})
        out[b + "mlp.down_proj.weight"] = (HIDDEN, INTER)
        out.update({b + "input_layernorm.weight": (HIDDEN,), b + "post_attention_layernorm.weight": (HIDDEN,)})
    out[m + "norm.weight"] = (HIDDEN,)
    out["language_model.lm_head.weight"] = (VOCAB, HIDDEN)
    return out


def random_tensor(name: str, shape: tuple[int, ...], g: torch.Generator) -> torch.Tensor:
    if name.endswith("scale_factor"):
        return 0.5 + 0.1 * torch.randn(shape, generator=g)  # large enough that each block shows
    if "norm" in name and name.endswith("weight"):
        return 1.0 + 0.1 * torch.randn(shape, generator=g)
    std = 0.5 if name.endswith(("pos_embed", "cls_token", "reg_token", "embed_tokens.weight")) else 0.08
    return std * torch.randn(shape, generator=g)


def build_tokenizer(folder: Path) -> int:
    """A LLaMA-like byte-fallback BPE tokenizer.json (+ the release's small JSON files); returns the <PAD> id."""
    from tokenizers import AddedToken, Tokenizer, normalizers
    from tokenizers.models import BPE

    vocab: dict[str, int] = {"<unk>": 0, "<s>": 1, "</s>": 2}
    vocab.update({f"<0x{b:02X}>": 3 + b for b in range(256)})
    vocab["▁"] = len(vocab)  # 259
    for ch in sorted({c for w in WORDS for c in w} - {"▁"}):
        vocab[ch] = len(vocab)
    merges: list[tuple[str, str]] = []
    for w in WORDS:
        for i in range(1, len(w)):
            left, right = w[:i], w[i]
            if left + right not in vocab:
                merges.append((left, right))
                vocab[left + right] = len(vocab)
    tok = Tokenizer(BPE(vocab=vocab, merges=merges, unk_token="<unk>", byte_fallback=True, fuse_unk=True))
    tok.normalizer = normalizers.Sequence([normalizers.Prepend("▁"), normalizers.Replace(" ", "▁")])
    tok.add_special_tokens([AddedToken(t, normalized=False, special=True) for t in ("<unk>", "<s>", "</s>")])
    tok.add_special_tokens([AddedToken("<PAD>", normalized=False, special=True)])
    pad = tok.token_to_id("<PAD>")
    assert pad == len(vocab) and pad < VOCAB
    tok.save(str(folder / "tokenizer.json"))
    (folder / "added_tokens.json").write_text(json.dumps({"<PAD>": pad}))
    (folder / "special_tokens_map.json").write_text(
        json.dumps({"bos_token": "<s>", "eos_token": "</s>", "pad_token": "<PAD>", "unk_token": "<unk>"})
    )
    (folder / "tokenizer_config.json").write_text(
        json.dumps(
            {
                "add_bos_token": True,
                "add_eos_token": False,
                "legacy": False,
                "model_max_length": 2048,
                "padding_side": "right",
                "tokenizer_class": "LlamaTokenizer",
            }
        )
    )
    return pad


def config_json(pad: int) -> dict:
    """The release's config.json (as the full-size fixture writes it), with the small LLaMA's sizes in text_config."""
    from tests.tooling import openvla_fixture_writer

    cfg = openvla_fixture_writer().config_json(pad, VOCAB)
    cfg["text_config"].update(
        hidden_size=HIDDEN,
        intermediate_size=INTER,
        num_hidden_layers=LAYERS,
        num_attention_heads=HEADS,
        num_key_value_heads=HEADS,
    )
    return cfg


def write_openvla(
    folder: Path,
    seed: int = 0,
    drop: str | None = None,
    extra: str | None = None,
    reshape: str | None = None,
) -> Path:
    """Write the tiny release into `folder` (3 shards + index, config, tokenizer). `drop` leaves a tensor out,
    `extra` adds one, `reshape` stores one with its first dimension one larger."""
    folder.mkdir(parents=True, exist_ok=True)
    pad = build_tokenizer(folder)
    (folder / "config.json").write_text(json.dumps(config_json(pad), indent=2, sort_keys=True))
    g = torch.Generator().manual_seed(seed)
    names = published_tensors()
    tensors = {}
    for k, shape in names.items():
        if k == reshape:
            shape = (shape[0] + 1,) + shape[1:]
        tensors[k] = random_tensor(k, shape, g).to(torch.bfloat16)
    if drop is not None:
        del tensors[drop]
    if extra is not None:
        tensors[extra] = torch.zeros(3, dtype=torch.bfloat16)
    keys = list(tensors)
    cut1 = keys.index("language_model.model.layers.0.mlp.up_proj.weight")  # as the release: mid-layer
    lm_head = [k for k in keys if k.startswith("language_model.lm_head")]
    shards = [keys[:cut1], [k for k in keys[cut1:] if k not in lm_head], lm_head]
    weight_map, total = {}, 0
    for i, ks in enumerate(shards, start=1):
        name = f"model-{i:05d}-of-{len(shards):05d}.safetensors"
        save_file({k: tensors[k].contiguous() for k in ks}, str(folder / name), metadata={"format": "pt"})
        for k in ks:
            weight_map[k] = name
            total += tensors[k].numel() * 2
    index = {"metadata": {"total_size": total}, "weight_map": dict(sorted(weight_map.items()))}
    (folder / "model.safetensors.index.json").write_text(json.dumps(index, indent=2, sort_keys=True))
    return folder


def tiny_overrides(folder: Path) -> dict:
    """`paper` preset overrides that fit the tiny release (and keep AtlasVLA's own modules small)."""
    return dict(
        openvla_weights=str(folder),
        vision_dim=DINO_W + SIGLIP_W,
        d_model=HIDDEN,
        backbone_depth=LAYERS,
        backbone_heads=HEADS,
        backbone_ffn_mult=INTER / HIDDEN,
        vocab_size=VOCAB,
        retrieval_heads=4,
        dit_dim=32,
        dit_depth=1,
        dit_heads=4,
        world_capacity=512,
        ego_len=4,
        ddim_steps=2,
    )
