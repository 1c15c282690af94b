"""`atlasvla train-expert`: the action expert fine-tuned on conditions cached from a frozen model."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from atlasvla.model.checkpoint import save_checkpoint
from atlasvla.model.config import AtlasConfig, get_preset
from atlasvla.model.network import AtlasVLA
from atlasvla.model.normalize import ActionStats
from atlasvla.model.policy import AtlasPolicy, EpisodeSpec, Observation
from atlasvla.training.clips import prepare_episode
from atlasvla.training.train_expert import cache_conditions, expert_loss, expert_parameters

from .test_training import synthetic_episode, write_synthetic_dataset

pytestmark = pytest.mark.slow(seconds=40)  # its measured seconds: tests/conftest.py starts the longest files first


def _small():
    return get_preset("tiny", image_size=64, ego_len=4, world_capacity=256)


def _data_and_parent(tmp_path: Path, cfg: AtlasConfig, episodes: int, T: int) -> tuple[Path, AtlasVLA, ActionStats]:
    """``episodes`` synthetic episodes in ``tmp_path/data``, an untrained parent checkpoint in ``tmp_path/parent``."""
    data = tmp_path / "data"
    data.mkdir()
    eps = write_synthetic_dataset(data, episodes, T=T)
    model = AtlasVLA(cfg)
    stats = ActionStats.from_actions(np.concatenate([e.actions for e in eps]))
    save_checkpoint(tmp_path / "parent", model, cfg, stats, {"note": "made by the test"})
    return data, model, stats


def _train_expert_cmd(parent: Path, data: Path, out: Path, batch: int, *args: str) -> list[str]:
    """``atlasvla train-expert`` of ``parent`` on ``data`` into ``out``, one thread, no progress bar, then ``args``."""
    return [
        sys.executable,
        "-m",
        "atlasvla.cli",
        "train-expert",
        "--init-from",
        str(parent),
        "--data",
        str(data),
        "--out",
        str(out),
        "--batch",
        str(batch),
        "--threads",
        "1",
        "--no-progress",
        *args,
    ]


def test_cached_conditions_are_what_the_policy_computes_online():
    # Episodes of different lengths share one padded batch; each step's cached (C_ego, C_world) must be
    # what the served policy computes at that step of that episode (the same frames, one at a time).
    torch.manual_seed(0)
    cfg = _small()
    eps = [synthetic_episode(0, T=9), synthetic_episode(1, T=6)]
    stats = ActionStats.from_actions(np.concatenate([e.actions for e in eps]))
    pol = AtlasPolicy(AtlasVLA(cfg), stats, "test")
    prepared = [prepare_episode(e, cfg, stats) for e in eps]
    cache = cache_conditions(pol.model, prepared, batch=2)
    assert len(cache) == 15 and cache.ego.shape[1:] == (cfg.ego_queries, cfg.d_model)
    assert cache.episode.tolist() == [0, 1] * 6 + [0] * 3  # step-major, padding left out
    seen: list[torch.Tensor] = []  # what the subgoal head reads: (C_ego, C_world) flattened, side by side

    def keep_input(module: torch.nn.Module, args: tuple[torch.Tensor, ...]) -> None:
        seen.append(args[0])

    assert pol.model.subgoal_head is not None
    pol.model.subgoal_head.register_forward_pre_hook(keep_input)
    for i, e in enumerate(eps):
        assert e.depth is not None
        fx, fy, cx, cy, w, h = e.intrinsics
        state = pol.new_state([EpisodeSpec(e.instruction, fx, fy, cx, cy, w, h, e.hand_to_camera, 0)])
        for t in range(len(e.actions)):
            seen.clear()
            state = pol.step(state, [Observation(e.rgb[t], e.ee_pose[t], float(e.gripper[t]), t, e.depth[t])]).state
            row = ((cache.episode == i) & (cache.step == t)).nonzero()[0, 0]
            ego, world = seen[0][0].view(2, cfg.ego_queries, cfg.d_model)
            torch.testing.assert_close(cache.ego[row], ego, atol=1e-5, rtol=1e-4)
            torch.testing.assert_close(cache.world[row], world, atol=1e-5, rtol=1e-4)
            assert torch.equal(cache.targets[row], torch.from_numpy(prepared[i]["targets"][t]))


def test_the_expert_stage_fits_the_cache_and_leaves_the_encoder_untouched():
    torch.manual_seed(0)
    cfg = _small()
    model = AtlasVLA(cfg)
    eps = [synthetic_episode(s) for s in range(3)]
    stats = ActionStats.from_actions(np.concatenate([e.actions for e in eps]))
    cache = cache_conditions(model, [prepare_episode(e, cfg, stats) for e in eps])
    before = {n: p.detach().clone() for n, p in model.named_parameters()}
    trained = {id(p) for p in expert_parameters(model)}
    for p in model.parameters():
        p.requires_grad_(id(p) in trained)
    opt = torch.optim.AdamW(expert_parameters(model), lr=1e-3)
    everything = torch.arange(len(cache))

    def held_out_loss():  # fixed noise draws, so before and after are comparable
        with torch.no_grad():
            return float(expert_loss(model, cache, everything, torch.Generator().manual_seed(5))[0])

    first = held_out_loss()
    g = torch.Generator().manual_seed(1)
    for _ in range(30):  # 0.21 of the first loss after 25 steps (2026-12-25), 0.07 after 150
        loss, parts = expert_loss(model, cache, torch.randint(0, len(cache), (32,), generator=g), g)
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert held_out_loss() < 0.6 * first
    assert set(parts) == {"diffusion", "subgoal"}
    changed = {n for n, p in model.named_parameters() if not torch.equal(p, before[n])}
    assert changed and all(n.startswith(("denoiser.", "subgoal_head.")) for n in changed)
    assert any(n.startswith("subgoal_head.") for n in changed) and any(n.startswith("denoiser.") for n in changed)


def test_expert_parameters_can_leave_the_subgoal_head_frozen():
    model = AtlasVLA(get_preset("tiny"))
    names = {id(p): n for n, p in model.named_parameters()}
    assert not any(names[id(p)].startswith("subgoal_head.") for p in expert_parameters(model, train_subgoal=False))
    assert {names[id(p)].split(".")[0] for p in expert_parameters(model)} == {"denoiser", "subgoal_head"}


def test_train_expert_cli_writes_a_checkpoint_with_the_parents_encoder_and_resumes(tmp_path):
    torch.manual_seed(0)
    cfg = _small()
    data, parent_model, stats = _data_and_parent(tmp_path, cfg, 3, T=8)
    out = tmp_path / "expert"
    cmd = _train_expert_cmd(tmp_path / "parent", data, out, 16, "--save-every", "3")
    env = dict(os.environ, OMP_NUM_THREADS="1")
    subprocess.run(cmd + ["--steps", "3"], check=True, env=env, timeout=300)
    meta = json.loads((out / "meta.json").read_text())
    assert meta["step"] == 3 and meta["cached_steps"] == 24 and np.isfinite(meta["final_loss"])
    assert meta["command"].startswith("atlasvla train-expert --init-from ")
    assert meta["trained"] == "denoiser+subgoal_head"
    assert (out / "loss_curve.png").stat().st_size > 1000
    resumed = subprocess.run(
        cmd + ["--steps", "6", "--resume"], check=True, env=env, timeout=300, capture_output=True, text=True
    )
    events = [json.loads(x) for x in resumed.stdout.splitlines() if x.startswith('{"event"')]
    assert [(x["event"], x["step"]) for x in events] == [("start", 3), ("saved", 6)]
    assert events[0]["cached_steps"] == 24 and np.isfinite(events[1]["loss"])
    assert json.loads((out / "meta.json").read_text())["step"] == 6
    assert len(json.loads((out / "losses.json").read_text())) == 6
    wrong = subprocess.run(
        _train_expert_cmd(tmp_path / "other", data, out, 16, "--save-every", "3", "--steps", "9", "--resume"),
        env=env,
        timeout=300,
        capture_output=True,
        text=True,
    )
    assert wrong.returncode != 0 and "is not the parent" in wrong.stderr
    assert json.loads((out / "meta.json").read_text())["step"] == 6  # nothing was overwritten
    # resuming a finished run trains nothing and caches nothing (a rerun recipe passes straight through)
    before = (out / "model.safetensors").read_bytes()
    again = subprocess.run(cmd + ["--steps", "6", "--resume"], env=env, timeout=300, capture_output=True, text=True)
    assert again.returncode == 0 and "cached the conditions" not in again.stdout + again.stderr
    assert json.loads(again.stdout.strip().splitlines()[-1])["steps"] == 6
    assert (out / "model.safetensors").read_bytes() == before
    child = AtlasPolicy.from_checkpoint(out)
    assert child.stats == stats and child.config == cfg
    parent = dict(parent_model.named_parameters())
    for n, p in child.model.named_parameters():
        same = torch.equal(p, parent[n])
        assert same != n.startswith(("denoiser.", "subgoal_head.")), n


def test_train_expert_subgoal_final_is_recorded_in_the_new_config(tmp_path):
    torch.manual_seed(0)
    cfg = _small()
    assert not cfg.subgoal_final
    data, _, _ = _data_and_parent(tmp_path, cfg, 2, T=6)
    out = tmp_path / "expert"
    subprocess.run(
        _train_expert_cmd(tmp_path / "parent", data, out, 8, "--steps", "1", "--subgoal-final"),
        check=True,
        env=dict(os.environ, OMP_NUM_THREADS="1"),
        timeout=300,
    )
    child = AtlasPolicy.from_checkpoint(out)
    assert child.config == cfg.replace(subgoal_final=True)


def test_train_expert_cfg_joint_dropout_is_recorded_in_the_new_config(tmp_path):
    torch.manual_seed(0)
    cfg = _small().replace(cfg_joint_dropout=0.0)
    data, _, _ = _data_and_parent(tmp_path, cfg, 2, T=6)
    out = tmp_path / "expert"
    subprocess.run(
        _train_expert_cmd(tmp_path / "parent", data, out, 8, "--steps", "1", "--cfg-joint-dropout", "0.2"),
        check=True,
        env=dict(os.environ, OMP_NUM_THREADS="1"),
        timeout=300,
    )
    assert AtlasPolicy.from_checkpoint(out).config == cfg.replace(cfg_joint_dropout=0.2)
