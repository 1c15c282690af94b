"""The paper preset loads an OpenVLA checkpoint folder as published (a tiny random one in exactly the release's
layout, written by tests/model/openvla_layout.py): strictly, with the towers, projector, LLM and token order that
OpenVLA runs."""

import json
import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from safetensors import safe_open

from atlasvla.model.config import get_preset
from atlasvla.model.hf_adapters import AdapterError
from atlasvla.model.network import AtlasVLA
from atlasvla.model.openvla import inventory, load_openvla_weights
from atlasvla.model.policy import AtlasPolicy

from . import openvla_layout as ov
from .conftest import make_obs, make_spec

S = 224


@pytest.fixture(scope="module")
def release(tmp_path_factory):
    return ov.write_openvla(tmp_path_factory.mktemp("openvla") / "openvla-7b")


@pytest.fixture(scope="module")
def policy(release):
    return AtlasPolicy.from_preset("paper", seed=0, **ov.tiny_overrides(release))


def stored(folder) -> dict[str, torch.Tensor]:
    index = json.loads((folder / "model.safetensors.index.json").read_text())["weight_map"]
    out = {}
    for name in sorted(set(index.values())):
        with safe_open(str(folder / name), framework="pt") as f:
            out.update({k: f.get_tensor(k) for k in f.keys()})
    return out


# what the loader may leave unread: the LM head, each tower's last block (index 2 of 3) and final norm, SigLIP's
# attention pool
def not_needed(name: str) -> bool:
    v = "vision_backbone."
    return (
        name == "language_model.lm_head.weight"
        or name.startswith((v + "featurizer.blocks.2.", v + "fused_featurizer.blocks.2."))
        or name.startswith((v + "featurizer.norm.", v + "fused_featurizer.norm.", v + "fused_featurizer.attn_pool."))
    )


def test_the_published_inventory_of_openvla_7b_is_reproduced():
    inv, unused = inventory()
    names = list(inv)
    assert len(names) == 982  # 685 vision + 6 projector + 291 language (FACTS, GQ-prov)
    assert sum(n.startswith("vision_backbone.") for n in names) == 685
    assert sum(n.startswith("projector.") for n in names) == 6
    assert sum(n.startswith("language_model.") for n in names) == 291
    assert sum(math.prod(s) for s in inv.values()) == 7_541_237_184  # = total_size 15082474368 / 2 bytes
    assert inv["vision_backbone.featurizer.reg_token"] == (1, 4, 1024)
    assert inv["vision_backbone.featurizer.pos_embed"] == (1, 256, 1024)
    assert inv["vision_backbone.fused_featurizer.blocks.26.mlp.fc1.weight"] == (4304, 1152)
    assert inv["projector.fc1.weight"] == (8704, 2176) and inv["projector.fc3.weight"] == (4096, 4096)
    assert inv["language_model.model.embed_tokens.weight"] == (32064, 4096)
    v = "vision_backbone."
    skip = (v + "featurizer.blocks.23.", v + "fused_featurizer.blocks.26.", v + "featurizer.norm.")
    skip += (v + "fused_featurizer.norm.", v + "fused_featurizer.attn_pool.", "language_model.lm_head.")
    assert unused == {n for n in names if n.startswith(skip)}
    assert len(unused) == 1 + 14 + 2 + 12 + 2 + 13  # lm_head, DINOv2's last block + norm, SigLIP's + MAP head


def test_strict_load_consumes_every_published_tensor(release, policy):
    tensors = stored(release)
    assert len(tensors) == len(ov.published_tensors())
    state = policy.model.state_dict()
    used = 0
    for name, t in tensors.items():
        if not_needed(name):
            continue
        ours = (
            name.replace("vision_backbone.", "vision.", 1)
            .replace("projector.", "vis_proj.", 1)
            .replace("language_model.model.", "backbone.", 1)
        )
        assert torch.equal(state[ours], t.float()), name
        used += 1
    pretrained = [k for k in state if k.split(".")[0] in ("vision", "vis_proj", "backbone")]
    assert used == len(pretrained)  # every parameter of the three parts came from the folder
    result = load_openvla_weights(AtlasVLA(policy.config), release)
    assert set(result["skipped"]) == {n for n in tensors if not_needed(n)}
    assert not any(p.requires_grad for p in policy.model.vision.parameters())  # frozen towers
    assert all(p.requires_grad for p in policy.model.vis_proj.parameters())
    assert all(p.requires_grad for p in policy.model.backbone.parameters())


@pytest.mark.parametrize(
    "change, named",
    [
        ({"drop": "language_model.model.layers.1.mlp.down_proj.weight"}, "language_model.model.layers.1.mlp.down_proj"),
        ({"drop": "language_model.lm_head.weight"}, "language_model.lm_head.weight"),  # unused, but published
        ({"drop": "vision_backbone.featurizer.reg_token"}, "vision_backbone.featurizer.reg_token"),
        ({"extra": "vision_backbone.featurizer.mask_token"}, "vision_backbone.featurizer.mask_token"),
        ({"reshape": "projector.fc2.weight"}, "projector.fc2.weight"),
        ({"reshape": "vision_backbone.fused_featurizer.blocks.1.attn.qkv.weight"}, "blocks.1.attn.qkv.weight"),
    ],
)
def test_a_missing_extra_or_wrong_shaped_tensor_is_refused_by_name(tmp_path, change, named):
    folder = ov.write_openvla(tmp_path / "bad", **change)
    with pytest.raises(AdapterError, match=named.replace(".", r"\.")):
        AtlasVLA(get_preset("paper", **ov.tiny_overrides(folder)))


def test_an_index_that_names_a_tensor_in_the_wrong_shard_is_refused(tmp_path):
    folder = ov.write_openvla(tmp_path / "ov")
    path = folder / "model.safetensors.index.json"
    index = json.loads(path.read_text())
    index["weight_map"]["projector.fc1.bias"] = "model-00003-of-00003.safetensors"
    path.write_text(json.dumps(index))
    with pytest.raises(AdapterError, match="projector.fc1.bias"):
        AtlasVLA(get_preset("paper", **ov.tiny_overrides(folder)))


def test_a_config_that_does_not_fit_the_folder_or_another_model_is_refused(release, tmp_path):
    with pytest.raises(AdapterError, match="d_model is 128 but the folder has 64"):
        AtlasVLA(get_preset("paper", **{**ov.tiny_overrides(release), "d_model": 128}))
    other = ov.write_openvla(tmp_path / "other")
    cfg = json.loads((other / "config.json").read_text())
    cfg["timm_model_ids"] = ["vit_large_patch14_dinov2.lvd142m", "vit_so400m_patch14_siglip_224"]
    (other / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(AdapterError, match="timm_model_ids"):
        AtlasVLA(get_preset("paper", **ov.tiny_overrides(other)))


def test_each_tower_gives_256_patch_tokens_without_class_or_register_tokens(policy):
    vision = policy.model.vision
    px = vision.preprocess(torch.rand(2, 3, S, S))
    dino, siglip = torch.split(px, [3, 3], dim=1)
    assert vision.featurizer(dino).shape == (2, (224 // 14) ** 2, ov.DINO_W)
    assert vision.fused_featurizer(siglip).shape == (2, 256, ov.SIGLIP_W)
    assert vision(torch.rand(2, 3, S, S)).shape == (2, 256, ov.DINO_W + ov.SIGLIP_W)


def test_pixels_are_normalised_per_tower_as_the_release_stores_it(policy):
    img = torch.rand(1, 3, S, S)
    px = policy.model.vision.preprocess(img)
    mean = torch.tensor([0.484375, 0.455078125, 0.40625]).view(1, 3, 1, 1)  # preprocessor_config.json (bf16)
    std = torch.tensor([0.228515625, 0.2236328125, 0.224609375]).view(1, 3, 1, 1)
    torch.testing.assert_close(px[:, :3], (img - mean) / std)
    torch.testing.assert_close(px[:, 3:], (img - 0.5) / 0.5)
    small = policy.model.vision.preprocess(torch.rand(1, 3, 112, 112))  # resize-naive to 224 first
    assert small.shape == (1, 6, S, S)


def _vit_by_hand(w, prefix, x, heads, blocks, dino):
    """timm's ViT forward written out from the stored tensors: patches + positions, [cls, regs], blocks."""
    p = f"vision_backbone.{prefix}."

    def lin(h, name):
        return F.linear(h, w[name + ".weight"].float(), w[name + ".bias"].float())

    def ln(h, name):
        return F.layer_norm(h, h.shape[-1:], w[name + ".weight"].float(), w[name + ".bias"].float(), eps=1e-6)

    h = F.conv2d(x, w[p + "patch_embed.proj.weight"].float(), w[p + "patch_embed.proj.bias"].float(), stride=14)
    h = h.flatten(2).transpose(1, 2) + w[p + "pos_embed"].float()
    n_prefix = 0
    if dino:
        h = torch.cat([w[p + "cls_token"].float(), w[p + "reg_token"].float(), h], 1)
        n_prefix = 5
    B, N, D = h.shape
    for i in range(blocks):
        b = f"{p}blocks.{i}."
        qkv = lin(ln(h, b + "norm1"), b + "attn.qkv").reshape(B, N, 3, heads, D // heads).permute(2, 0, 3, 1, 4)
        att = torch.softmax(qkv[0] @ qkv[1].transpose(-1, -2) / math.sqrt(D // heads), -1) @ qkv[2]
        a = lin(att.transpose(1, 2).reshape(B, N, D), b + "attn.proj")
        h = h + (a * w[b + "ls1.scale_factor"].float() if dino else a)
        m = lin(F.gelu(lin(ln(h, b + "norm2"), b + "mlp.fc1")), b + "mlp.fc2")
        h = h + (m * w[b + "ls2.scale_factor"].float() if dino else m)
    return h[:, n_prefix:]


def test_features_come_from_the_second_to_last_block(release, policy):
    w = stored(release)
    vision = policy.model.vision
    px = vision.preprocess(torch.rand(1, 3, S, S))
    dino, siglip = torch.split(px, [3, 3], dim=1)
    for prefix, x, tower, is_dino in (
        ("featurizer", dino, vision.featurizer, True),
        ("fused_featurizer", siglip, vision.fused_featurizer, False),
    ):
        got = tower(x)
        torch.testing.assert_close(got, _vit_by_hand(w, prefix, x, 16, ov.DEPTH - 1, is_dino), atol=1e-4, rtol=1e-4)
        last = _vit_by_hand(w, prefix, x, 16, ov.DEPTH, is_dino)
        assert (got - last).abs().max() > 1e-2  # not the last block's output


def test_the_projector_is_openvlas_fused_gelu_mlp(release, policy):
    w = {k: v.float() for k, v in stored(release).items() if k.startswith("projector.")}
    x = torch.randn(2, 256, ov.DINO_W + ov.SIGLIP_W)
    h = F.gelu(F.linear(x, w["projector.fc1.weight"], w["projector.fc1.bias"]))
    h = F.gelu(F.linear(h, w["projector.fc2.weight"], w["projector.fc2.bias"]))
    ref = F.linear(h, w["projector.fc3.weight"], w["projector.fc3.bias"])
    torch.testing.assert_close(policy.model.vis_proj(x), ref)


def _capture(policy, instruction="Put the red cube in the tray"):
    """One step; the embedding table's input ids, the projected patches and the first layer's input."""
    got = {}
    bb = policy.model.backbone
    hooks = [
        bb.embed_tokens.register_forward_hook(lambda m, i, o: got.__setitem__("ids", i[0].clone())),
        policy.model.vis_proj.register_forward_hook(lambda m, i, o: got.__setitem__("patches", o.clone())),
        bb.layers[0].register_forward_pre_hook(lambda m, a: got.__setitem__("x", a[0].clone())),
    ]
    try:
        st = policy.new_state([make_spec(size=S, instruction=instruction)])
        policy.step(st, [make_obs(np.random.default_rng(0), 0, size=S)])
    finally:
        for h in hooks:
            h.remove()
    return got


def test_the_backbone_reads_the_llama_tokenizers_ids_of_openvlas_prompt(release, policy):
    from tokenizers import Tokenizer

    got = _capture(policy)
    tok = Tokenizer.from_file(str(release / "tokenizer.json"))
    prompt = "In: What action should the robot take to put the red cube in the tray?\nOut:"
    expected = [1] + tok.encode(prompt, add_special_tokens=False).ids + [tok.token_to_id("▁")]
    assert got["ids"][0].tolist() == expected
    assert expected[0] == 1 and 13 in expected  # <s>, and "\n" as the byte token <0x0A>
    assert max(expected) < 256 + 3 + 200 and got["ids"][0].tolist() != list(b"In: What")  # not byte ids


def test_image_patches_sit_right_after_bos_then_the_text(policy):
    got = _capture(policy)
    x, ids, patches = got["x"][0], got["ids"][0], got["patches"][0]
    emb = policy.model.backbone.embed_tokens.weight
    torch.testing.assert_close(x[0], emb[1])  # BOS
    torch.testing.assert_close(x[1:257], patches)  # the 256 projected patches
    torch.testing.assert_close(x[257 : 257 + len(ids) - 1], emb[ids[1:]])  # the rest of the prompt


def test_an_episode_acts_the_same_alone_or_batched_with_a_longer_instruction(policy):
    rng = np.random.default_rng(3)
    frame = make_obs(rng, 0, size=S)
    short = make_spec(size=S, instruction="put the red cube in the tray")
    long = make_spec(1, size=S, instruction="put the red cube in the tray, then the green cube, then the blue cube")
    alone = policy.step(policy.new_state([short]), [frame]).actions[0]
    both = policy.step(policy.new_state([short, long]), [frame, frame]).actions
    np.testing.assert_allclose(both[0], alone, atol=1e-5)


def test_a_checkpoint_of_the_paper_preset_reloads_with_the_same_actions(policy, tmp_path):
    ck = policy.save(tmp_path / "ck")
    again = AtlasPolicy.from_checkpoint(ck)
    spec, frame = make_spec(size=S), make_obs(np.random.default_rng(1), 0, size=S)
    a = policy.step(policy.new_state([spec]), [frame]).actions
    b = again.step(again.new_state([spec]), [frame]).actions
    np.testing.assert_array_equal(a, b)
