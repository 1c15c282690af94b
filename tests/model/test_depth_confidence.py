"""Depth and its confidence c_t (Eq. 2, 5): only metric Depth Anything checkpoints give metres, the
estimator's confidence falls at depth edges, and the learned head's confidence is trained to rank its
own errors."""

import json

import pytest
import torch

from atlasvla.model.checkpoint import config_from_json
from atlasvla.model.config import ConfigError, get_preset
from atlasvla.model.encoders import DepthHead, depth_confidence_loss
from atlasvla.model.hf_adapters import AdapterError, edge_confidence
from atlasvla.model.network import AtlasVLA, MemoryState, StepBatch

S, PATCH = 28, 14


def _depth_anything(folder, **kind):
    """A tiny Depth Anything checkpoint in Hugging Face layout; `kind`: depth_estimation_type / max_depth."""
    transformers = pytest.importorskip("transformers")
    from safetensors.torch import save_file

    bb = transformers.Dinov2Config(
        hidden_size=16,
        num_hidden_layers=4,
        num_attention_heads=2,
        intermediate_size=32,
        image_size=S,
        patch_size=PATCH,
        out_features=["stage1", "stage2", "stage3", "stage4"],
        reshape_hidden_states=False,
    )
    torch.manual_seed(0)
    model = transformers.DepthAnythingForDepthEstimation(
        transformers.DepthAnythingConfig(
            backbone_config=bb,
            reassemble_hidden_size=16,
            neck_hidden_sizes=[8, 8, 16, 16],
            fusion_hidden_size=8,
            head_hidden_size=4,
            **kind,
        )
    )
    with torch.no_grad():  # a live head: the default init of the last conv gives a constant map
        for p in model.head.parameters():
            p.normal_(0.0, 0.5)
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "config.json").write_text(model.config.to_json_string())
    save_file({k: v.contiguous() for k, v in model.state_dict().items()}, str(folder / "model.safetensors"))
    return model.eval()


# ---- (a) metric or refused -----------------------------------------------------------------------
def test_a_relative_depth_anything_checkpoint_is_refused_without_a_scale(tmp_path):
    from atlasvla.model.hf_adapters import PretrainedDepth

    _depth_anything(tmp_path / "rel", depth_estimation_type="relative")
    with pytest.raises(AdapterError, match="relative"):
        PretrainedDepth(tmp_path / "rel")
    cfg = get_preset("tiny", image_size=S, patch_size=PATCH, keypoint_stride=2, depth_weights=str(tmp_path / "rel"))
    with pytest.raises(AdapterError, match="depth_scale_m"):
        AtlasVLA(cfg)
    # a config.json without the field is relative (transformers' default) and refused too
    raw = json.loads((tmp_path / "rel" / "config.json").read_text())
    raw.pop("depth_estimation_type", None)
    (tmp_path / "rel" / "config.json").write_text(json.dumps(raw))
    with pytest.raises(AdapterError, match="relative"):
        PretrainedDepth(tmp_path / "rel")


def test_a_relative_checkpoint_with_a_scale_gives_the_scale_over_its_inverse_depth(tmp_path):
    from atlasvla.model.hf_adapters import PretrainedDepth

    ref = _depth_anything(tmp_path / "rel", depth_estimation_type="relative")
    est = PretrainedDepth(tmp_path / "rel", scale_m=0.4)
    img = torch.rand(2, 3, S, S)
    with torch.no_grad():
        mean = torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1)
        std = torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1)
        inv = ref(pixel_values=(img - mean) / std).predicted_depth
    d, c = est(img)
    pos = inv > 0
    assert pos.any()
    torch.testing.assert_close(d[pos], 0.4 / inv[pos])
    assert (c[~pos] == 0).all() and (d[~pos] == 0).all()  # no inverse depth: no depth, no weight


def test_a_metric_checkpoint_loads_and_refuses_a_scale_or_a_missing_range(tmp_path):
    from atlasvla.model.hf_adapters import PretrainedDepth

    _depth_anything(tmp_path / "m", depth_estimation_type="metric", max_depth=2)
    d, c = PretrainedDepth(tmp_path / "m")(torch.rand(1, 3, S, S))
    assert ((d > 0) & (d <= 2)).all() and ((c >= 0) & (c <= 1)).all()
    with pytest.raises(AdapterError, match="metric"):
        PretrainedDepth(tmp_path / "m", scale_m=0.4)
    raw = json.loads((tmp_path / "m" / "config.json").read_text())
    raw["max_depth"] = None
    (tmp_path / "m" / "config.json").write_text(json.dumps(raw))
    with pytest.raises(AdapterError, match="max_depth"):
        PretrainedDepth(tmp_path / "m")


def test_depth_scale_must_not_be_negative():
    with pytest.raises(ConfigError, match="depth_scale_m"):
        get_preset("tiny", depth_scale_m=-1.0)


# ---- (b) the estimator's confidence proxy ----------------------------------------------------------
def _tilted_table_with_a_box(H: int = 64) -> torch.Tensor:
    """A plane receding from 0.40 to 0.55 m down the frame, and a box 0.1 m nearer in columns 24-39."""
    rows = torch.linspace(0.40, 0.55, H)[:, None].expand(H, H).clone()
    rows[:, 24:40] -= 0.1
    return rows[None]


def test_estimated_depth_confidence_varies_and_is_lowest_at_depth_discontinuities():
    d = _tilted_table_with_a_box()
    c = edge_confidence(d)
    edge_cols = [23, 24, 39, 40]  # either side of the box's two sides
    smooth = torch.ones(64, dtype=torch.bool)
    smooth[22:26] = False
    smooth[38:42] = False
    assert c[0][:, edge_cols].max() < 0.1  # a 0.1 m step at ~0.45 m: |log step| ~ 0.25
    assert c[0][:, smooth].min() > 0.8  # the tilted plane (log-depth 0.008 a pixel at most) stays trusted
    assert c.std() > 0.1
    # relative: the same at any depth scale
    torch.testing.assert_close(edge_confidence(d * 3.0), c)


def test_pixels_without_a_positive_depth_get_no_confidence():
    d = _tilted_table_with_a_box()
    d[0, :5, :5] = 0.0
    d[0, 10, 10] = float("nan")
    c = edge_confidence(d)
    assert (c[0, :5, :5] == 0).all() and c[0, 10, 10] == 0 and torch.isfinite(c).all()


# ---- (c) the learned head's confidence is supervised -------------------------------------------------
def _heteroscedastic(g: torch.Generator, tokens: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """Targets [B, 16, 16] for 4 x 4 patches of 4 x 4 sub-pixels: a depth the tokens determine, times
    fresh log-normal noise of std 0.4 on the patches whose token has feature 0 > 0, exact elsewhere."""
    B = tokens.shape[0]
    base = 0.3 + 0.4 * torch.sigmoid(tokens @ w)  # [B, 16]
    noisy = (tokens[..., 0] > 0).float() * 0.4  # [B, 16]
    per_px = lambda x: x.view(B, 4, 4, 1, 1).expand(B, 4, 4, 4, 4).permute(0, 1, 3, 2, 4).reshape(B, 16, 16)  # noqa: E731
    return per_px(base) * torch.exp(per_px(noisy) * torch.randn(B, 16, 16, generator=g))


def test_training_reduces_the_confidence_loss_and_the_confidence_ranks_pixels_by_their_error():
    torch.manual_seed(0)
    g = torch.Generator().manual_seed(0)
    tokens = torch.randn(32, 16, 24, generator=g)
    w = torch.randn(24, generator=g)
    head = DepthHead(24, 4)
    valid = torch.ones(32, 16, 16, dtype=torch.bool)
    opt = torch.optim.Adam(head.parameters(), lr=3e-3)
    conf_losses = []
    for _ in range(400):
        target = _heteroscedastic(g, tokens, w)
        out = head(tokens)
        assert out.log_error is not None
        l_depth = (out.depth.log() - target.log()).abs().mean()
        l_conf = depth_confidence_loss(out.log_error, out.depth, target, valid)
        opt.zero_grad()
        (l_depth + l_conf).backward()
        opt.step()
        conf_losses.append(float(l_conf.detach()))
    assert sum(conf_losses[-20:]) < 0.6 * sum(conf_losses[:20]), (conf_losses[:3], conf_losses[-3:])
    with torch.no_grad():
        target = _heteroscedastic(g, tokens, w)  # a fresh draw: the error itself is not predictable, its size is
        out = head(tokens)
        err = (out.depth.log() - target.log()).abs().flatten()
        conf = out.confidence.flatten()
    assert torch.corrcoef(torch.stack([conf, err]))[0, 1] < -0.3
    assert conf.std() > 0.1 and ((conf > 0) & (conf <= 1)).all()


def test_the_confidence_loss_never_moves_the_depth():
    head = DepthHead(8, 2)
    out = head(torch.randn(1, 4, 8))
    assert out.log_error is not None
    depth = out.depth.detach().requires_grad_(True)
    loss = depth_confidence_loss(out.log_error, depth, torch.full_like(depth, 0.5), torch.ones_like(depth).bool())
    loss.backward()
    assert depth.grad is None or (depth.grad == 0).all()


def _batch(cfg, B: int = 2) -> StepBatch:
    g = torch.Generator().manual_seed(0)
    S_ = cfg.image_size
    pose = torch.eye(4).repeat(B, 1, 1)
    pose[:, :3, 3] = torch.tensor([0.5, 0.0, 0.4])
    K = torch.tensor([[S_ / 1.15, 0.0, S_ / 2], [0.0, S_ / 1.15, S_ / 2], [0.0, 0.0, 1.0]]).repeat(B, 1, 1)
    ids = torch.randint(0, 256, (B, 8), generator=g)
    return StepBatch(
        image=torch.rand(B, 3, S_, S_, generator=g),
        depth=0.3 + 0.2 * torch.rand(B, S_, S_, generator=g),
        has_depth=torch.ones(B, dtype=torch.bool),
        K=K,
        hand_to_camera=torch.eye(4).repeat(B, 1, 1),
        ee_pose=pose,
        gripper=torch.zeros(B),
        step=torch.zeros(B, dtype=torch.long),
        text_ids=ids,
        text_mask=torch.ones(B, 8, dtype=torch.bool),
    )


def _forward(cfg):
    torch.manual_seed(0)
    m = AtlasVLA(cfg).train()
    b = _batch(cfg)
    mem: MemoryState = m.empty_memory(2)
    losses, _ = m(mem, b, torch.ones(2, dtype=torch.bool), torch.rand(2, cfg.chunk_len, 7) * 2 - 1)
    return m, losses


def test_new_models_train_the_depth_confidence_old_checkpoints_keep_the_unsupervised_sigmoid():
    cfg = get_preset("tiny", image_size=64, world_capacity=256, ego_len=4)
    m, losses = _forward(cfg)
    assert m.depth_head.confidence == "error" and float(losses["depth_conf"].detach()) > 0
    losses["depth_conf"].backward()
    assert m.depth_head.mlp[-1].weight.grad.abs().sum() > 0
    legacy = config_from_json({k: v for k, v in cfg.to_dict().items() if k != "depth_conf_loss_weight"})
    assert legacy.depth_conf_loss_weight == 0.0
    m_old, losses_old = _forward(legacy)
    assert m_old.depth_head.confidence == "sigmoid" and "depth_conf" not in losses_old
    assert set(losses_old) == {"diffusion", "depth", "subgoal"}
