"""Policy-level behaviour: explicit state, batching, checkpoints, ablations, sizes."""

import dataclasses
import json

import numpy as np
import pytest
import torch

from atlasvla.model.checkpoint import CheckpointError
from atlasvla.model.config import ABLATIONS, ConfigError, get_preset
from atlasvla.model.info import describe
from atlasvla.model.policy import AtlasPolicy, PolicyState

from .conftest import make_obs, make_spec


def _run(policy, specs, frames):
    state = policy.new_state(specs)
    outs = []
    for obs in frames:
        out = policy.step(state, obs)
        state = out.state
        outs.append(out)
    return outs, state


def test_batched_episodes_never_mix_state():
    p = AtlasPolicy.from_preset("tiny")
    rng = np.random.default_rng(0)
    a_frames = [make_obs(rng, t) for t in range(6)]
    b_frames = [make_obs(rng, t) for t in range(6)]
    c_frames = [make_obs(rng, t, depth=False) for t in range(6)]
    alone, st_alone = _run(p, [make_spec(1)], [[a] for a in a_frames])
    with_b, st_b = _run(p, [make_spec(1), make_spec(2)], [[a, b] for a, b in zip(a_frames, b_frames)])
    with_c, st_c = _run(p, [make_spec(1), make_spec(3)], [[a, c] for a, c in zip(a_frames, c_frames)])
    for x, y, z in zip(alone, with_b, with_c):
        np.testing.assert_allclose(x.actions[0], y.actions[0], atol=1e-4)
        np.testing.assert_allclose(x.actions[0], z.actions[0], atol=1e-4)
    # another episode's frames cannot change this episode's memory
    torch.testing.assert_close(st_alone.memory.world.feat[0], st_b.memory.world.feat[0], atol=1e-4, rtol=1e-4)
    assert torch.equal(st_b.memory.world.key[0], st_c.memory.world.key[0])
    assert not torch.equal(st_b.memory.world.key[1], st_c.memory.world.key[1])


def test_stack_and_unstack_round_trip_states():
    p = AtlasPolicy.from_preset("tiny")
    rng = np.random.default_rng(1)
    st = p.new_state([make_spec(1), make_spec(2)])
    st = p.step(st, [make_obs(rng, 0), make_obs(rng, 0)]).state
    parts = st.unstack()
    again = PolicyState.stack(parts)
    assert torch.equal(again.memory.world.key, st.memory.world.key)
    assert torch.equal(again.memory.ego.entries, st.memory.ego.entries)


def test_reset_slot_starts_a_fresh_episode_without_touching_others():
    p = AtlasPolicy.from_preset("tiny")
    rng = np.random.default_rng(2)
    st = p.new_state([make_spec(1), make_spec(2)])
    st = p.step(st, [make_obs(rng, 0), make_obs(rng, 0)]).state
    st2 = p.reset_slot(st, 1, make_spec(5))
    assert st2.memory.world.num_tokens()[1] == 0 and st2.memory.ego.filled()[1] == 0
    assert torch.equal(st2.memory.world.key[0], st.memory.world.key[0])


def test_actions_have_chunk_shape_and_binary_gripper():
    p = AtlasPolicy.from_preset("tiny")
    out = p.step(p.new_state([make_spec()]), [make_obs(np.random.default_rng(0), 0)])
    assert out.actions.shape == (1, 16, 7) and out.actions.dtype == np.float32
    assert set(np.unique(out.actions[..., 6]).tolist()) <= {0.0, 1.0}
    assert out.world_tokens[0] > 0 and out.world_anchored[0] == out.world_tokens[0] and out.ego_entries[0] == 1


def test_frames_of_another_size_are_resized_with_matching_intrinsics():
    p = AtlasPolicy.from_preset("tiny")
    rng = np.random.default_rng(0)
    out = p.step(p.new_state([make_spec(size=224)]), [make_obs(rng, 0, size=224)])
    assert out.actions.shape == (1, 16, 7)
    m = p.world_map(out.state, 0)
    assert m["centers"].shape[1] == 3 and len(m["centers"]) == out.world_tokens[0]
    # every point lies roughly 0.25-0.4 m in front of the camera (below the gripper)
    assert (m["centroids"][:, 2] < 0.35 - 0.2).all()


def test_checkpoint_round_trip_gives_identical_actions(tmp_path):
    p = AtlasPolicy.from_preset("tiny", seed=3)
    rng = np.random.default_rng(0)
    frames = [[make_obs(rng, t)] for t in range(3)]
    p.save(tmp_path / "ck", meta={"note": "test"})
    q = AtlasPolicy.from_checkpoint(tmp_path / "ck")
    a, _ = _run(p, [make_spec(4)], frames)
    b, _ = _run(q, [make_spec(4)], frames)
    for x, y in zip(a, b):
        assert np.array_equal(x.actions, y.actions)
    assert q.checkpoint_id and not q.checkpoint_id.startswith("untrained")


def test_checkpoint_loading_refuses_mismatched_or_foreign_files(tmp_path):
    p = AtlasPolicy.from_preset("tiny")
    ck = p.save(tmp_path / "ck")
    cfg = json.loads((ck / "config.json").read_text())
    cfg["d_model"] = 64  # weights no longer fit
    (ck / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(CheckpointError, match="does not match"):
        AtlasPolicy.from_checkpoint(ck)
    cfg["d_model"] = 128
    cfg["bogus"] = 1
    (ck / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(CheckpointError, match="unknown config field"):
        AtlasPolicy.from_checkpoint(ck)
    del cfg["bogus"]
    (ck / "config.json").write_text(json.dumps(cfg))
    import pickle

    (ck / "model.safetensors").write_bytes(pickle.dumps({"x": 1}))  # a pickle is never unpickled
    with pytest.raises(CheckpointError, match="unreadable"):
        AtlasPolicy.from_checkpoint(ck)
    with pytest.raises(CheckpointError, match="missing"):
        AtlasPolicy.from_checkpoint(tmp_path / "nothing")


@pytest.mark.parametrize("ablation", ABLATIONS)
def test_each_ablation_switch_changes_the_computation(ablation):
    rng = np.random.default_rng(0)
    frames = [[make_obs(rng, t)] for t in range(3)]
    full = AtlasPolicy.from_preset("tiny", seed=0)
    abl = AtlasPolicy(type(full.model)(full.config.with_ablations([ablation])), full.stats, "x")
    abl.model.load_state_dict(full.model.state_dict())
    a, sa = _run(full, [make_spec(0)], frames)
    b, sb = _run(abl, [make_spec(0)], frames)
    assert abl.config.ablations() == [ablation]
    assert not np.allclose(a[-1].actions, b[-1].actions, atol=1e-6)
    if ablation == "world":
        assert sb.memory.world.num_tokens()[0] == 0
    if ablation == "ego":
        assert sb.memory.ego.filled()[0] == 0
    if ablation == "world_update":
        assert sb.memory.world.num_tokens()[0] == 3 * full.config.tokens_per_frame


def test_config_validation_rejects_bad_values():
    with pytest.raises(ConfigError):
        get_preset("tiny", image_size=100)
    with pytest.raises(ConfigError):
        get_preset("tiny", world_decay=0.0)
    with pytest.raises(ConfigError):
        get_preset("tiny", world_capacity=10)
    with pytest.raises(ConfigError, match="execute_steps"):
        get_preset("tiny", execute_steps=17)  # more than the 16 actions of a chunk
    with pytest.raises(ConfigError):
        get_preset("huge")
    with pytest.raises(ConfigError):
        get_preset("tiny").with_ablations(["nonsense"])
    with pytest.raises(dataclasses.FrozenInstanceError):
        get_preset("tiny").image_size = 3  # type: ignore[misc]  # frozen: the assignment must fail


def test_paper_preset_is_counted_on_the_meta_device_with_a_300m_dit():
    info = describe("paper")
    assert info["counted_on"] == "meta"
    assert 250e6 < info["parameters"]["action_dit"] < 350e6
    assert 6.0e9 < info["parameters"]["backbone"] < 7.2e9  # LLaMA-2 7B-shaped
    assert info["tokens_per_frame"] == 256
    tiny = describe("tiny")
    assert tiny["parameters"]["total"] < 20e6


def test_llama_weights_load_by_name_from_a_local_folder(tmp_path):
    from safetensors.torch import save_file

    from atlasvla.model.backbone import LlamaBackbone, load_llama_weights

    cfg = get_preset("tiny", backbone="llama2", d_model=64, backbone_heads=4, backbone_depth=2, retrieval_heads=4)
    torch.manual_seed(0)
    src = LlamaBackbone(cfg)
    save_file({"model." + k: v.contiguous() for k, v in src.state_dict().items()}, str(tmp_path / "model.safetensors"))
    dst = LlamaBackbone(cfg)
    load_llama_weights(dst, tmp_path)
    for k, v in src.state_dict().items():
        assert torch.equal(v, dst.state_dict()[k])
    save_file({"model.norm.weight": torch.ones(64)}, str(tmp_path / "model.safetensors"))
    with pytest.raises(ValueError, match="missing"):
        load_llama_weights(dst, tmp_path)


def test_half_precision_export_loads_and_acts_like_the_original(tmp_path):
    from atlasvla.model.checkpoint import export_checkpoint

    p = AtlasPolicy.from_preset("tiny", seed=2)
    src = p.save(tmp_path / "src")
    (src / "train_state.pt").write_bytes(b"optimizer state stays behind")
    dst = export_checkpoint(src, tmp_path / "ship")
    assert not (dst / "train_state.pt").exists()
    assert (dst / "model.safetensors").stat().st_size < 0.6 * (src / "model.safetensors").stat().st_size
    q = AtlasPolicy.from_checkpoint(dst)
    rng = np.random.default_rng(0)
    o = make_obs(rng, 0)
    a = p.step(p.new_state([make_spec()]), [o]).actions
    b = q.step(q.new_state([make_spec()]), [o]).actions
    span = np.array(p.stats.q99[:6]) - np.array(p.stats.q01[:6])
    assert (np.abs(a[..., :6] - b[..., :6]) < 0.01 * span).all()  # within 1% of the action range
    assert np.array_equal(a[..., 6], b[..., 6])


def test_the_bundled_checkpoint_is_the_default_and_loads_strictly():
    from atlasvla.model.policy import DEFAULT_CHECKPOINT

    meta = json.loads((DEFAULT_CHECKPOINT / "meta.json").read_text())
    assert (
        meta["step"] > 0
        and meta["final_loss"] > 0
        and ("atlasvla train" in meta["command"] or "atlasvla.training.train" in meta["command"])
    )
    p = AtlasPolicy.default()
    assert not p.checkpoint_id.startswith("untrained") and p.config.preset == "tiny"
    out = p.step(p.new_state([make_spec()]), [make_obs(np.random.default_rng(0), 0)])
    assert np.isfinite(out.actions).all()
    # the stats are the dataset's, not the untrained defaults
    assert p.stats.q99 != type(p.stats).default().q99


def test_a_warm_start_adds_the_keypoint_stem_without_changing_the_actions(tmp_path):
    from atlasvla.model.checkpoint import load_weights_for_finetuning, read_config
    from atlasvla.model.network import AtlasVLA

    old = AtlasPolicy.from_preset("tiny", seed=3, keypoints=0, subgoal_loss_weight=0.0, subgoal_cond=False)
    old.save(tmp_path / "old")
    cfg, stats = read_config(tmp_path / "old")
    assert cfg.keypoints == 0  # an older checkpoint: no stem, no subgoal head
    new_model = AtlasVLA(cfg.replace(keypoints=8, subgoal_loss_weight=1.0))
    fresh = load_weights_for_finetuning(tmp_path / "old", new_model)
    assert fresh and {n.split(".")[0] for n in fresh} == {"keypoints", "kp_to_queries", "kp_to_cond", "subgoal_head"}
    new = AtlasPolicy(new_model, stats, "warm")
    rng = np.random.default_rng(0)
    frames = [[make_obs(rng, t)] for t in range(3)]
    a, _ = _run(old, [make_spec(4)], frames)
    b, _ = _run(new, [make_spec(4)], frames)
    for x, y in zip(a, b):  # zero-initialised paths: same policy at step 0
        np.testing.assert_allclose(x.actions, y.actions, atol=1e-5)
    with pytest.raises(CheckpointError, match="cannot initialise"):  # shapes must still match
        load_weights_for_finetuning(tmp_path / "old", AtlasVLA(cfg.replace(d_model=64, backbone_heads=4)))


def test_a_warm_start_adds_the_subgoal_condition_without_changing_the_actions(tmp_path):
    from atlasvla.model.checkpoint import load_weights_for_finetuning, read_config
    from atlasvla.model.network import AtlasVLA

    old = AtlasPolicy.from_preset("tiny", seed=5, subgoal_cond=False)
    old.save(tmp_path / "old")
    cfg, stats = read_config(tmp_path / "old")
    new_model = AtlasVLA(cfg.replace(subgoal_cond=True))
    assert load_weights_for_finetuning(tmp_path / "old", new_model) == [
        "denoiser.goal.0.bias",
        "denoiser.goal.0.weight",
        "denoiser.goal.2.bias",
        "denoiser.goal.2.weight",
    ]
    new = AtlasPolicy(new_model, stats, "warm")
    rng = np.random.default_rng(1)
    frames = [[make_obs(rng, t)] for t in range(3)]
    for x, y in zip(_run(old, [make_spec(6)], frames)[0], _run(new, [make_spec(6)], frames)[0]):
        np.testing.assert_allclose(x.actions, y.actions, atol=1e-5)


def test_the_subgoal_condition_needs_the_subgoal_loss():
    with pytest.raises(ConfigError, match="subgoal_cond"):
        get_preset("tiny").replace(subgoal_cond=True, subgoal_loss_weight=0.0)


def test_an_instruction_longer_than_the_model_reads_is_reported_not_silently_cut(caplog):
    from atlasvla.model.policy import _warn_if_cut

    _warn_if_cut.cache_clear()  # said once per process and instruction
    policy = AtlasPolicy.from_preset("tiny", seed=0)
    limit = policy.config.max_text_tokens - 2
    long = "put the yellow cube in the tray, then the green cube"  # 52 bytes > 46
    assert len(long) > limit
    with caplog.at_level("WARNING", logger="atlasvla.model.policy"):
        state = policy.new_state([make_spec(instruction=long), make_spec(1)])
    msgs = [r.getMessage() for r in caplog.records]
    assert len(msgs) == 1 and "52 bytes" in msgs[0] and repr(long[:limit]) in msgs[0]
    assert int(state.text_mask[0].sum()) == policy.config.max_text_tokens  # what it kept: the first 46 bytes
    caplog.clear()
    with caplog.at_level("WARNING", logger="atlasvla.model.policy"):
        policy.new_state([make_spec(instruction="put the red cube in the tray")])
        policy.new_state([make_spec(instruction=long)])  # the same one again: said once
    assert not caplog.records


def test_the_config_defaults_are_the_tiny_preset_and_paper_keeps_the_papers_paths():
    from atlasvla.model.config import AtlasConfig

    assert AtlasConfig() == get_preset("tiny")
    tiny = get_preset("tiny")
    assert tiny.keypoints == 8 and tiny.subgoal_loss_weight == 1.0 and tiny.subgoal_cond and not tiny.subgoal_final
    paper = get_preset("paper")
    assert paper.keypoints == 0 and paper.subgoal_loss_weight == 0.0 and not paper.subgoal_cond


def test_an_older_checkpoint_without_the_newer_fields_loads_as_it_was_trained(tmp_path):
    from atlasvla.model.checkpoint import LEGACY_CONFIG, read_config

    old = AtlasPolicy.from_preset("tiny", seed=4, **LEGACY_CONFIG)  # trained before the newer fields existed
    ck = old.save(tmp_path / "old")
    cfg = json.loads((ck / "config.json").read_text())
    for k in LEGACY_CONFIG:  # written before these fields existed
        del cfg[k]
    (ck / "config.json").write_text(json.dumps(cfg))
    loaded, _ = read_config(ck)
    assert loaded == old.config
    expected = {
        "keypoints": 0,
        "subgoal_loss_weight": 0.0,
        "subgoal_cond": False,
        "subgoal_final": False,
        "depth_conf_loss_weight": 0.0,
        "ddim_spacing": "leading",
        "cfg_joint_dropout": 0.0,
    }
    assert {k: getattr(loaded, k) for k in expected} == expected
    again = AtlasPolicy.from_checkpoint(ck)  # strict: exactly the weights of that network
    for k, v in old.model.state_dict().items():
        assert torch.equal(v, again.model.state_dict()[k])


def test_the_bundled_checkpoint_loads_its_recorded_config_and_exactly_its_stored_weights():
    from safetensors.torch import load_file

    from atlasvla.model.checkpoint import LEGACY_CONFIG
    from atlasvla.model.policy import DEFAULT_CHECKPOINT

    recorded = json.loads((DEFAULT_CHECKPOINT / "config.json").read_text())
    p = AtlasPolicy.from_checkpoint(DEFAULT_CHECKPOINT)
    expected = {**{k: v for k, v in LEGACY_CONFIG.items() if k not in recorded}, **recorded}
    assert p.config.to_dict() == expected
    assert p.config.keypoints == 8 and p.config.subgoal_cond and not p.config.subgoal_final
    stored = load_file(str(DEFAULT_CHECKPOINT / "model.safetensors"))
    state = p.model.state_dict()
    assert set(stored) == set(state)
    for k, v in stored.items():  # float16 storage, widened exactly to float32
        assert torch.equal(state[k], v.to(state[k].dtype)), k
