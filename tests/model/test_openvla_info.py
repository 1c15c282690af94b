"""`atlasvla info`: parameters per part, bf16 weight bytes and per-episode state bytes, counted without
allocating the 7B model."""

import json

import pytest
import torch

from atlasvla.cli import main
from atlasvla.model.config import get_preset
from atlasvla.model.info import count_parameters, describe
from atlasvla.model.network import AtlasVLA


def _state_bytes(cfg, float_bytes=4):
    """One episode's world slot table and ego bank, by hand: key/last_seen int64, anchored bool, the rest floats."""
    C, d = cfg.world_capacity, cfg.d_model
    world = C * 8 + C * d * float_bytes + C * float_bytes + C * 8 + C * 3 * float_bytes + C
    ego = cfg.ego_len * cfg.ego_queries * d * float_bytes + 2 * cfg.ego_len * float_bytes
    return world, ego


def test_info_reports_parts_weight_bytes_and_episode_state_of_tiny():
    info = describe("tiny")
    model = AtlasVLA(get_preset("tiny"))
    total = sum(p.numel() for p in model.parameters())
    parts = info["parts"]
    assert parts["vision_towers"] == sum(p.numel() for p in model.vision.parameters())
    assert parts["projector"] == sum(p.numel() for p in model.vis_proj.parameters())
    assert parts["llm"] == sum(p.numel() for p in model.backbone.parameters())
    assert sum(parts.values()) == total == info["parameters"]["total"]
    assert info["weight_bytes"] == {"bfloat16": 2 * total, "float32": 4 * total}
    world, ego = _state_bytes(get_preset("tiny"))
    st = info["episode_state_bytes"]
    assert (st["world"], st["ego"], st["total"]) == (world, ego, world + ego)
    assert st["world_bf16"] == _state_bytes(get_preset("tiny"), 2)[0]
    assert "openvla_release" not in info


def test_paper_info_counts_the_openvla_7b_parts_on_the_meta_device(capsys):
    assert main(["info", "--preset", "paper", "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["counted_on"] == "meta"
    parts = info["parts"]
    assert 6.5e9 < parts["llm"] < 6.7e9  # LLaMA-2 7B without its LM head
    assert 0.6e9 < parts["vision_towers"] < 0.75e9  # DINOv2-L + SigLIP so400m up to their second-to-last blocks
    assert parts["projector"] == 2176 * 8704 + 8704 + 8704 * 4096 + 4096 + 4096 * 4096 + 4096
    assert 7e9 < info["parameters"]["total"] < 9.5e9
    assert info["weight_bytes"]["bfloat16"] == 2 * info["parameters"]["total"]
    world, ego = _state_bytes(get_preset("paper"))
    assert info["episode_state_bytes"]["total"] == world + ego  # 2048 slots x 4096 wide + the bank
    assert info["backbone_tokens"] == 2048
    rel = info["openvla_release"]
    assert rel["tensors"] == 982 and rel["parameters"] == 7_541_237_184
    # what the loader copies is exactly the towers + projector + LLM as built
    loaded = rel["parameters"] - rel["skipped_parameters"]
    assert loaded == parts["vision_towers"] + parts["projector"] + parts["llm"]


@pytest.mark.parametrize("flag", [[], ["--json"]])
def test_info_prints_for_the_tiny_preset(capsys, flag):
    assert main(["info", "--preset", "tiny", *flag]) == 0
    text = capsys.readouterr().out
    assert ("episode_state_bytes" in text) if flag else ("state per episode" in text and "bfloat16" in text)


@pytest.mark.parametrize(
    "preset, overrides",
    [("tiny", {}), ("tiny", {"keypoints": 0, "subgoal_loss_weight": 0.0, "subgoal_cond": False}), ("paper", {})],
)
def test_the_parameter_groups_add_up_to_the_total_with_nothing_left_over(preset, overrides):
    cfg = get_preset(preset, **overrides)
    with torch.device("meta" if preset == "paper" else "cpu"):
        model = AtlasVLA(cfg)
    counts = count_parameters(model)
    assert (
        sum(v for k, v in counts.items() if k != "total")
        == counts["total"]
        == sum(p.numel() for p in model.parameters())
    )
    assert counts["other"] == 0  # every module of the network belongs to a named group
    assert (counts["keypoints"] > 0) == (cfg.keypoints > 0)
    assert counts["subgoal_head"] == (
        0 if model.subgoal_head is None else sum(p.numel() for p in model.subgoal_head.parameters())
    )
