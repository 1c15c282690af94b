"""The whole model learns from a tiny synthetic sequence, through the same code path as inference."""

import numpy as np
import pytest
import torch

from atlasvla.model.config import get_preset
from atlasvla.model.network import AtlasVLA
from atlasvla.model.normalize import ActionStats
from atlasvla.training.clips import (
    EpisodeArrays,
    chunk_targets,
    clip_loss,
    collate_clips,
    episode_chunks,
    prepare_episode,
    subgoal_targets,
)


def synthetic_episode(seed: int, T: int = 12, size: int = 64) -> EpisodeArrays:
    rgb = np.zeros((T, size, size, 3), np.uint8)
    pose = np.tile(np.eye(4), (T, 1, 1))
    pose[:, :3, :3] = np.diag([1.0, -1.0, -1.0])
    actions = np.zeros((T, 7), np.float32)
    for t in range(T):
        x = 8 + (t * 2) % (size - 16)
        rgb[t, 20:30, x : x + 8] = [200, 30, 30]  # a moving red blob
        pose[t, :3, 3] = [0.4 + 0.01 * t, 0.0, 0.3]
        actions[t] = [0.01, 0.005 * np.sin(t / 3 + seed), -0.004, 0, 0, 0.02 * (t > T // 2), float(t > T // 2)]
    depth = np.full((T, size, size), 0.3, np.float32)
    f = size / 2 / np.tan(np.radians(30))
    return EpisodeArrays(
        rgb,
        depth,
        pose,
        (pose[:, 0, 0] * 0 + (np.arange(T) > T // 2)).astype(np.float32),
        actions,
        (f, f, size / 2, size / 2, size, size),
        np.eye(4),
        "push the red block",
    )


def write_synthetic_dataset(folder, n: int = 3, T: int = 8) -> list[EpisodeArrays]:
    """n synthetic episodes written as a real on-disk dataset (training/dataset.py); returns them."""
    from atlasvla.training.dataset import write_episode

    eps = [synthetic_episode(i, T=T) for i in range(n)]
    for i, e in enumerate(eps):
        assert e.depth is not None
        fx, fy, cx, cy, w, h = e.intrinsics
        write_episode(
            str(folder / f"episode_{i:06d}.h5"),
            wrist_rgb=e.rgb,
            depth=e.depth,
            ee_pose=e.ee_pose,
            gripper=e.gripper,
            joints=np.zeros((T, 7), np.float32),
            actions=e.actions,
            intrinsics=dict(fx=fx, fy=fy, cx=cx, cy=cy, width=w, height=h),
            hand_to_camera=e.hand_to_camera,
            instruction=e.instruction,
            task="synthetic",
            seed=i,
            success=True,
        )
    return eps


def test_chunk_targets_hold_still_past_the_end():
    a = np.arange(14, dtype=np.float32).reshape(2, 7)
    c = chunk_targets(a, 4)
    assert c.shape == (2, 4, 7)
    assert np.array_equal(c[1, 0], a[1]) and np.all(c[1, 1:, :6] == 0) and np.all(c[1, 1:, 6] == a[1, 6])


def test_recorded_chunks_are_the_training_targets_in_place_of_the_next_actions():
    import dataclasses

    ep = synthetic_episode(0, T=6)
    cfg = get_preset("tiny")
    stats = ActionStats.from_actions(ep.actions)
    plan = np.random.default_rng(1).normal(0, 0.01, (6, cfg.chunk_len + 2, 7)).astype(np.float32)
    with_plan = dataclasses.replace(ep, action_chunks=plan)
    got = prepare_episode(with_plan, cfg, stats)["targets"]
    np.testing.assert_allclose(got, stats.normalize(plan[:, : cfg.chunk_len]), atol=1e-6)
    plain = prepare_episode(ep, cfg, stats)["targets"]
    np.testing.assert_allclose(plain, stats.normalize(chunk_targets(ep.actions, cfg.chunk_len)), atol=1e-6)
    assert not np.allclose(got, plain)
    short = episode_chunks(dataclasses.replace(ep, action_chunks=plan[:, :3]), 5)  # a shorter plan holds still
    assert short.shape == (6, 5, 7) and np.all(short[:, 3:, :6] == 0) and np.all(short[:, 3:, 6] == plan[:, 2:3, 6])


@pytest.mark.slow(seconds=32)
def test_overfitting_a_tiny_sequence_drives_the_loss_down_and_every_path_learns():
    torch.manual_seed(0)
    cfg = get_preset("tiny", image_size=64, ego_len=4, world_capacity=256)  # clip of 12 > L = 4: the bank consolidates
    model = AtlasVLA(cfg).train()
    eps = [synthetic_episode(s) for s in range(2)]
    stats = ActionStats.from_actions(np.concatenate([e.actions for e in eps]))
    batch = collate_clips([prepare_episode(e, cfg, stats) for e in eps], 12, cfg)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3)
    g = torch.Generator().manual_seed(0)
    losses = []
    for it in range(15):  # the last five at 0.25 of the first five (2026-12-25; 0.17 after 30)
        opt.zero_grad()
        loss, parts, mem = clip_loss(model, batch, generator=g, tbptt=6, backward=True)
        if it == 0:
            grads = {n: (p.grad.abs().sum().item() if p.grad is not None else 0.0) for n, p in model.named_parameters()}
            for prefix in (
                "vision.",
                "world_retrieval.",
                "ego_retrieval.",
                "backbone.",
                "e_spatial.",
                "e_temporal.",
                "q_ego",
                "denoiser.blocks.0.world_attn.q",
                "denoiser.blocks.0.ego_attn.k",
                "depth_head.",
            ):
                assert sum(v for n, v in grads.items() if n.startswith(prefix)) > 0, prefix
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()
        losses.append(loss)
    assert (mem.ego.count.sum(1) == 12).all() and (mem.ego.filled() == 4).all()
    assert np.mean(losses[-5:]) < 0.5 * np.mean(losses[:5]), losses


def test_repeated_noise_draws_make_the_diffusion_loss_estimate_less_noisy():
    torch.manual_seed(0)
    cfg = get_preset("tiny", image_size=64, ego_len=4, world_capacity=256)
    model = AtlasVLA(cfg).train()
    from atlasvla.model.network import Conditions

    cond = Conditions(torch.randn(3, cfg.ego_queries, cfg.d_model), torch.randn(3, cfg.ego_queries, cfg.d_model))
    actions = torch.rand(3, cfg.chunk_len, 7) * 2 - 1

    def spread(repeats: int) -> float:
        with torch.no_grad():
            vals = [
                model.diffusion_loss(cond, actions, torch.Generator().manual_seed(s), repeats=repeats).item()
                for s in range(40)
            ]
        return float(np.std(vals))

    assert spread(8) < 0.6 * spread(1)


def test_conditioning_probe_sees_identical_frames_as_identical_and_reports_the_demo_spread():
    from atlasvla.training.clips import conditioning_probe

    torch.manual_seed(0)
    cfg = get_preset("tiny", image_size=64, ego_len=4, world_capacity=256)
    model = AtlasVLA(cfg)
    eps = [synthetic_episode(s) for s in range(3)]
    for e, dx in zip(eps, (0.0, 0.01, 0.02)):
        e.actions[:, 0] += dx  # demos that differ in x
    stats = ActionStats.from_actions(np.concatenate([e.actions for e in eps]))
    prep = [prepare_episode(e, cfg, stats) for e in eps]
    same = conditioning_probe(model, [prep[0]] * 4, stats)  # one layout four times
    assert same["pred_std_x"] < 1e-6 and same["pred_std_y"] < 1e-6  # same frame + same noise -> same chunk
    diff = conditioning_probe(model, prep, stats)
    demo_x = stats.unnormalize(np.stack([p["targets"][0] for p in prep]))[:, :8, 0].mean(1)
    assert abs(diff["demo_std_x"] - demo_x.std()) < 1e-6 and diff["demo_std_x"] > 0.005
    assert model.training  # the probe restores train mode


def test_subgoal_targets_point_from_each_step_to_the_next_gripper_event():
    T = 8
    pose = np.tile(np.eye(4), (T, 1, 1))
    pose[:, 0, 3] = 0.01 * np.arange(T) ** 2  # x = 0, .01, .04, .09, .16, .25, .36, .49
    pose[:, 2, 3] = 0.3
    actions = np.zeros((T, 7), np.float32)
    actions[3:6, 6] = 1.0  # close at step 3 (grasp), open at step 6 (release)
    sub = subgoal_targets(pose, actions, scale_m=0.1)
    assert sub.shape == (T, 4)
    np.testing.assert_allclose(sub[0], [0.9, 0, 0, 1], atol=1e-6)  # (0.09 - 0) / 0.1
    np.testing.assert_allclose(sub[2], [0.5, 0, 0, 1], atol=1e-6)  # (0.09 - 0.04) / 0.1
    np.testing.assert_allclose(sub[3], [2.7, 0, 0, 1], atol=1e-6)  # at the grasp: the release is next
    np.testing.assert_allclose(sub[5], [1.1, 0, 0, 1], atol=1e-6)
    assert np.all(sub[6:] == 0)  # after the last event: no target


def test_subgoal_final_makes_the_end_of_the_demonstration_the_last_target():
    T = 8
    pose = np.tile(np.eye(4), (T, 1, 1))
    pose[:, 0, 3] = 0.01 * np.arange(T) ** 2
    actions = np.zeros((T, 7), np.float32)
    actions[3:, 6] = 1.0  # grasp at step 3, then carry: no further gripper event
    plain = subgoal_targets(pose, actions, scale_m=0.1)
    assert np.all(plain[3:] == 0)  # without it the carry has no target
    sub = subgoal_targets(pose, actions, scale_m=0.1, final=True)
    np.testing.assert_allclose(sub[:3], plain[:3])  # before the grasp: unchanged
    np.testing.assert_allclose(sub[3], [4.0, 0, 0, 1], atol=1e-6)  # (0.49 - 0.09) / 0.1: where it ends
    np.testing.assert_allclose(sub[6], [1.3, 0, 0, 1], atol=1e-6)  # (0.49 - 0.36) / 0.1
    assert np.all(sub[7] == 0)  # the last step itself has nothing left
    # a demonstration whose last gripper event is its last step gets no extra target
    actions2 = np.zeros((T, 7), np.float32)
    actions2[T - 1, 6] = 1.0
    np.testing.assert_allclose(subgoal_targets(pose, actions2, 0.1, final=True), subgoal_targets(pose, actions2, 0.1))


def _blob_episode(i: int, T: int = 6, size: int = 64) -> EpisodeArrays:
    """Same start pose and instruction for every i; only the image says where the grasp will be."""
    rgb = np.full((T, size, size, 3), 90, np.uint8)
    col = 16 * i
    rgb[:, 8:56, col : col + 16] = [220, 40, 40]  # a tall block in column i of the 4 x 4 patch grid
    pose = np.tile(np.eye(4), (T, 1, 1))
    pose[:, :3, :3] = np.diag([1.0, -1.0, -1.0])
    pose[:, :3, 3] = [0.4, 0.0, 0.3]
    pose[3:, 0, 3] = 0.3 + 0.06 * i  # the grasp at step 3 lies under the blob
    actions = np.zeros((T, 7), np.float32)
    actions[3:, 6] = 1.0
    actions[:3, 0] = 0.02 * (i - 1.5)
    f = size / 2 / np.tan(np.radians(30))
    return EpisodeArrays(
        rgb,
        np.full((T, size, size), 0.3, np.float32),
        pose,
        actions[:, 6].copy(),
        actions,
        (f, f, size / 2, size / 2, size, size),
        np.eye(4),
        "pick up the red block",
    )


def test_the_subgoal_loss_teaches_the_conditioning_where_the_target_is():
    torch.manual_seed(0)
    cfg = get_preset("tiny", image_size=64, ego_len=4, world_capacity=256)
    assert (
        cfg.subgoal_loss_weight > 0
        and AtlasVLA(cfg.replace(subgoal_loss_weight=0.0, subgoal_cond=False)).subgoal_head is None
    )
    model = AtlasVLA(cfg).train()
    eps = [_blob_episode(i) for i in range(4)]
    stats = ActionStats.from_actions(np.concatenate([e.actions for e in eps]))
    prep = [prepare_episode(e, cfg, stats) for e in eps]
    clip = collate_clips(prep, 1, cfg)  # the first frame only
    target = clip.subgoal[:, 0, :3]
    assert target[:, 0].std() > 0.5 and torch.all(clip.subgoal[:, 0, 3] == 1)

    def predict():
        model.eval()
        with torch.no_grad():
            cond, _, _ = model.observe(model.empty_memory(4), clip.step_batch(0, torch.device("cpu"), 0))
            out = model.predict_subgoal(cond)
        model.train()
        return out

    before = ((predict() - target) ** 2).mean().item()
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3)
    g = torch.Generator().manual_seed(0)
    for it in range(60):  # ~40 needed with the keypoint stem; ~140 without it (keypoints=0)
        opt.zero_grad()
        _, parts, _ = clip_loss(model, clip, generator=g, backward=True)
        if it == 0:
            assert parts["subgoal"] > 0
            assert (
                sum(
                    p.grad.abs().sum().item()
                    for n, p in model.named_parameters()
                    if n.startswith("vision.") and p.grad is not None
                )
                > 0
            )
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()
    pred = predict()
    after = ((pred - target) ** 2).mean().item()
    # identical pose and text: only reading the image can order the four predictions correctly
    assert after < 0.2 * target[:, 0].var().item() and after < 0.2 * before, (before, after)
    assert np.corrcoef(pred[:, 0].numpy(), target[:, 0].numpy())[0, 1] > 0.9
    from atlasvla.training.clips import conditioning_probe  # the trainer's probe reports the same

    probe = conditioning_probe(model, prep, stats)
    grasp_x = target[:, 0].numpy() * cfg.subgoal_scale_m
    assert abs(probe["subgoal_spread_m"] - np.abs(grasp_x - grasp_x.mean()).mean() / 2) < 1e-6  # x and y averaged
    assert probe["subgoal_err_m"] < 0.5 * probe["subgoal_spread_m"]


def test_param_groups_give_the_stem_and_the_goal_path_their_own_lr_and_miss_no_parameter():
    from atlasvla.training.clips import param_groups

    m = AtlasVLA(get_preset("tiny"))
    assert m.denoiser.goal is not None  # `tiny` has the goal path
    groups = param_groups(m, keypoint_lr_mult=10.0, goal_lr_mult=4.0)
    ids = [id(p) for g in groups for p in g["params"]]
    assert len(ids) == len(set(ids)) == len(list(m.parameters()))
    by_mult = {g["lr_mult"]: {id(p) for p in g["params"]} for g in groups}
    assert m.keypoints is not None
    assert by_mult[4.0] == {id(p) for p in m.denoiser.goal.parameters()}
    assert by_mult[10.0] == {id(p) for p in m.keypoints.parameters()}
    plain = AtlasVLA(get_preset("tiny", subgoal_cond=False))  # no goal path: no empty group for it
    assert [g["lr_mult"] for g in param_groups(plain, 10.0, 4.0)] == [1.0, 10.0]


def test_training_and_serving_give_the_network_the_same_input_for_the_same_frame():
    # frames of another size (resized), depth with holes: prepare_episode -> collate_clips -> step_batch
    # must equal what the policy builds from the same frame in step() (one shared preprocess_frames)
    from atlasvla.model.policy import AtlasPolicy, EpisodeSpec, Observation, preprocess

    cfg = get_preset("tiny", image_size=64, ego_len=4, world_capacity=256)
    ep = synthetic_episode(0, T=3, size=100)
    ep.rgb[:] = np.random.default_rng(0).integers(0, 256, ep.rgb.shape, dtype=np.uint8)
    assert ep.depth is not None
    ep.depth[:] = np.random.default_rng(1).uniform(0.2, 0.6, ep.depth.shape)
    ep.depth[1, 10:30, 40:60] = np.nan
    stats = ActionStats.from_actions(ep.actions)
    clip = collate_clips([prepare_episode(ep, cfg, stats)], 3, cfg)
    policy = AtlasPolicy.from_config(cfg, stats)
    fx, fy, cx, cy, w, h = ep.intrinsics
    state = policy.new_state([EpisodeSpec(ep.instruction, fx, fy, cx, cy, w, h, ep.hand_to_camera)])
    cpu = torch.device("cpu")
    for t in range(3):
        obs = Observation(ep.rgb[t], ep.ee_pose[t], float(ep.gripper[t]), t, ep.depth[t])
        served, trained = preprocess(cfg, state, [obs], cpu), clip.step_batch(t, cpu, t)
        for name in ("image", "depth", "has_depth", "K", "hand_to_camera", "ee_pose", "gripper", "step"):
            a, b = getattr(served, name), getattr(trained, name)
            assert a.dtype == b.dtype and torch.equal(a, b), (t, name)
        assert torch.equal(served.text_ids[served.text_mask], trained.text_ids[trained.text_mask])
