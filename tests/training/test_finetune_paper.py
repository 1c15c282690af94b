"""The paper preset's fine-tuning recipe (training/finetune_paper.py) runs for real on the CPU: torchrun with one
process (gloo), FSDP, bf16 LLaMA layers, activation checkpointing, gradient accumulation, on a tiny OpenVLA-layout
folder and a tiny dataset written here; frozen towers stay as loaded, the trainable parts move, and the run
resumes from its train state."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from atlasvla.model.policy import AtlasPolicy

from ..model import openvla_layout as ov

pytest.importorskip("h5py")

ROOT = Path(__file__).resolve().parents[2]
RECIPE = ROOT / "training" / "recipes" / "finetune-paper.sh"


def write_dataset(folder: Path, episodes: int = 2, T: int = 3, size: int = 64) -> Path:
    from atlasvla.training.dataset import episode_path, write_episode, write_index

    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(0)
    f = (size / 2) / np.tan(np.radians(30))
    h2e = np.eye(4)
    h2e[:3, 3] = [0.05, 0.0, 0.02]
    for i in range(episodes):
        pose = np.tile(np.eye(4), (T, 1, 1))
        pose[:, :3, :3] = np.diag([1.0, -1.0, -1.0])
        pose[:, :3, 3] = [0.5, 0.0, 0.35] + 0.01 * np.arange(T)[:, None]
        actions = rng.uniform(-0.01, 0.01, (T, 7)).astype(np.float32)
        actions[:, 6] = [0, 1, 1][:T]
        write_episode(
            episode_path(str(folder), i),
            wrist_rgb=rng.integers(0, 256, (T, size, size, 3), dtype=np.uint8),
            depth=rng.uniform(0.25, 0.4, (T, size, size)).astype(np.float32),
            ee_pose=pose,
            gripper=actions[:, 6].copy(),
            joints=np.zeros((T, 7), np.float32),
            actions=actions,
            intrinsics=(f, f, size / 2, size / 2, size, size),
            hand_to_camera=h2e,
            instruction="put the red cube in the tray",
            task="pick-place",
            seed=i,
            success=True,
        )
    write_index(str(folder))
    return folder


@pytest.mark.slow
def test_finetune_recipe_trains_the_llm_and_the_memories_with_the_towers_frozen(tmp_path):
    release = ov.write_openvla(tmp_path / "openvla-7b")
    data = write_dataset(tmp_path / "data")
    out = tmp_path / "run"
    small = {k: v for k, v in ov.tiny_overrides(release).items() if k != "openvla_weights"}
    sets = [f"{k}={v}" for k, v in small.items()]
    env = dict(
        os.environ,
        SMOKE="1",
        OPENVLA=str(release),
        DATA=str(data),
        OUT=str(out),
        NPROC="1",
        PYTHON=sys.executable,
        TORCHRUN=str(Path(sys.executable).parent / "torchrun"),
        OMP_NUM_THREADS="1",
        EXTRA=" ".join(f"--set {s}" for s in sets),
    )
    for name in ("WORLD_SIZE", "RANK", "LOCAL_RANK", "MASTER_ADDR", "MASTER_PORT"):
        env.pop(name, None)
    run = subprocess.run(["bash", str(RECIPE)], env=env, capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stderr[-4000:]

    meta = json.loads((out / "meta.json").read_text())
    losses = json.loads((out / "losses.json").read_text())
    assert meta["step"] == 3 and len(losses) == 3 and all(np.isfinite(losses))
    assert meta["global_batch"] == 4 and meta["batch"] == 2 and meta["accumulation_steps"] == 2
    assert meta["precision"] == "bf16" and meta["activation_checkpointing"]

    trained = load_file(str(out / "model.safetensors"))
    published = {}
    for shard in sorted(release.glob("model-*.safetensors")):
        published.update(load_file(str(shard)))
    for name in ("vision_backbone.featurizer.blocks.0.attn.qkv.weight", "vision_backbone.fused_featurizer.pos_embed"):
        assert torch.equal(trained[name.replace("vision_backbone.", "vision.")], published[name].float())  # frozen
    moved = ["projector.fc1.weight", "language_model.model.layers.0.mlp.up_proj.weight"]
    for name in moved:
        ours = name.replace("projector.", "vis_proj.").replace("language_model.model.", "backbone.")
        assert not torch.equal(trained[ours], published[name].float()), name  # trained

    policy = AtlasPolicy.from_checkpoint(out)  # a checkpoint the policy loads
    assert policy.config.openvla_weights == str(release.resolve())

    # resumed for one more step from the sharded train state
    args = [sys.executable, "-m", "atlasvla.training.finetune_paper", "--data", str(data), "--out", str(out)]
    args += ["--steps", "4", "--global-batch", "4", "--batch", "2", "--loss-steps", "2", "--resume", "--warmup", "1"]
    again = subprocess.run(args, env=env, capture_output=True, text=True, timeout=600, cwd=tmp_path)
    assert again.returncode == 0, again.stderr[-4000:]
    assert json.loads((out / "meta.json").read_text())["step"] == 4
    assert json.loads((out / "losses.json").read_text())[:3] == losses
