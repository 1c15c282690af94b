"""The paper preset's pretrained parts load from local Hugging Face-layout folders (small weights made
here), strictly and frozen, and run inside the full AtlasVLA step."""

import json

import numpy as np
import pytest
import torch

transformers = pytest.importorskip("transformers")
from safetensors.torch import save_file  # noqa: E402

from atlasvla.model.backbone import LlamaBackbone  # noqa: E402
from atlasvla.model.config import get_preset  # noqa: E402
from atlasvla.model.hf_adapters import AdapterError, PretrainedDepth, PretrainedDualVision, edge_confidence  # noqa: E402
from atlasvla.model.policy import AtlasPolicy  # noqa: E402

from .conftest import make_obs, make_spec  # noqa: E402

S, PATCH = 56, 14


def _save(folder, model):
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "config.json").write_text(model.config.to_json_string())
    save_file({k: v.contiguous() for k, v in model.state_dict().items()}, str(folder / "model.safetensors"))


def _dino_cfg(**kw):
    args = dict(
        hidden_size=32, num_hidden_layers=2, num_attention_heads=2, intermediate_size=64, image_size=S, patch_size=PATCH
    )
    return transformers.Dinov2Config(**{**args, **kw})


@pytest.fixture(scope="module")
def weights(tmp_path_factory):
    root = tmp_path_factory.mktemp("pretrained")
    torch.manual_seed(0)
    _save(root / "vision" / "dinov2", transformers.Dinov2Model(_dino_cfg()))
    _save(
        root / "vision" / "siglip",
        transformers.SiglipVisionModel(
            transformers.SiglipVisionConfig(
                hidden_size=48,
                num_hidden_layers=2,
                num_attention_heads=2,
                intermediate_size=64,
                image_size=S,
                patch_size=PATCH,
            )
        ),
    )
    bb = _dino_cfg(
        num_hidden_layers=4, out_features=["stage1", "stage2", "stage3", "stage4"], reshape_hidden_states=False
    )
    _save(
        root / "depth",
        transformers.DepthAnythingForDepthEstimation(
            transformers.DepthAnythingConfig(
                backbone_config=bb,
                reassemble_hidden_size=32,
                neck_hidden_sizes=[8, 16, 32, 32],
                fusion_hidden_size=16,
                head_hidden_size=8,
                depth_estimation_type="metric",
                max_depth=3,
            )
        ),
    )
    return root


def test_dual_vision_matches_the_reference_models_and_is_frozen(weights):
    enc = PretrainedDualVision(weights / "vision")
    img = torch.rand(2, 3, S, S)
    out = enc(img)
    assert out.shape == (2, (S // PATCH) ** 2, 32 + 48)
    ref = transformers.Dinov2Model(_dino_cfg())
    ref.load_state_dict(enc.dino.state_dict())
    mean = torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1)
    std = torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1)
    torch.testing.assert_close(out[..., :32], ref.eval()(pixel_values=(img - mean) / std).last_hidden_state[:, 1:])
    assert not any(p.requires_grad for p in enc.parameters())
    enc.train()
    assert not enc.dino.training


def test_depth_anything_gives_metric_depth_at_frame_size(weights):
    d, c = PretrainedDepth(weights / "depth")(torch.rand(1, 3, S, S))
    assert d.shape == (1, S, S) and torch.isfinite(d).all() and (d > 0).all() and (d <= 3).all()
    torch.testing.assert_close(c, edge_confidence(d))  # no confidence from the model: the edge-aware proxy


def test_loading_refuses_incomplete_or_foreign_folders(weights, tmp_path):
    with pytest.raises(AdapterError, match="config.json"):
        PretrainedDualVision(tmp_path)
    bad = tmp_path / "v"
    (bad / "dinov2").mkdir(parents=True)
    (bad / "dinov2" / "config.json").write_text((weights / "vision" / "dinov2" / "config.json").read_text())
    save_file({"embeddings.cls_token": torch.zeros(1, 1, 32)}, str(bad / "dinov2" / "model.safetensors"))
    with pytest.raises(AdapterError, match="missing"):
        PretrainedDualVision(bad)


def test_atlasvla_steps_with_pretrained_vision_depth_and_llama_backbone(weights, tmp_path):
    llama_cfg = get_preset("tiny", backbone="llama2", d_model=64, backbone_heads=4, backbone_depth=2, retrieval_heads=4)
    torch.manual_seed(1)
    src = LlamaBackbone(llama_cfg)
    (tmp_path / "llama").mkdir()
    save_file(
        {"model." + k: v.contiguous() for k, v in src.state_dict().items()},
        str(tmp_path / "llama" / "model.safetensors"),
    )
    cfg = llama_cfg.replace(
        image_size=S,
        patch_size=PATCH,
        vision_dim=80,
        vision_weights=str(weights / "vision"),
        depth_weights=str(weights / "depth"),
        backbone_weights=str(tmp_path / "llama"),
    )
    p = AtlasPolicy.from_config(cfg)
    torch.testing.assert_close(
        p.model.backbone.state_dict()["layers.0.mlp.up_proj.weight"], src.state_dict()["layers.0.mlp.up_proj.weight"]
    )
    rng = np.random.default_rng(0)
    st = p.new_state([make_spec(size=S)])
    for t in range(2):  # no sensor depth: the Depth Anything adapter supplies it
        out = p.step(st, [make_obs(rng, t, size=S, depth=False)])
        st = out.state
    assert out.actions.shape == (1, 16, 7) and np.isfinite(out.actions).all()
    assert out.world_tokens[0] > 0
    ck = p.save(tmp_path / "ck")
    assert json.loads((ck / "config.json").read_text())["vision_weights"] == str(weights / "vision")
    q = AtlasPolicy.from_checkpoint(ck)
    assert np.array_equal(
        q.step(q.new_state([make_spec(size=S)]), [make_obs(np.random.default_rng(5), 0, size=S)]).actions,
        p.step(p.new_state([make_spec(size=S)]), [make_obs(np.random.default_rng(5), 0, size=S)]).actions,
    )
