"""What `atlasvla train` and `atlasvla train-expert` share around their optimizer steps.

- `trainable_files` / `episode_arrays` / `episode_actions`: the trainable episodes of dataset folders, one
  `EpisodeArrays` at a time (`load_dataset`: all at once).
- `lr_at` / `set_lr`: linear warmup, then a cosine decay to 10% of the base LR.
- `progress_line`: the JSON line a run without a progress bar prints at its start and after each save.
- `RunFolder`: the output folder of a run. `save` writes the checkpoint (model.safetensors, config,
  normalisation, meta), the train state (optimizer + step + losses, for `--resume`), losses.json and
  loss_curve.png; `resume` restores the optimizer and returns the progress to continue from.
  The train state is our own file, written with torch.save and read with weights_only=True.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from atlasvla.model.checkpoint import save_checkpoint
from atlasvla.model.config import AtlasConfig
from atlasvla.model.normalize import ActionStats

from .clips import EpisodeArrays


def trainable_files(folders: Sequence[str], max_episodes: int = 0) -> list[str]:
    """The files of every trainable episode (demonstrations and on-policy labelled ones, `dataset.trainable`)
    of `folders`, at most `max_episodes` per folder (0 = all). SystemExit if there is none."""
    from .dataset import list_episodes

    files: list[str] = []
    for folder in folders:
        found = list_episodes(folder, trainable_only=True)
        files += found[:max_episodes] if max_episodes else found
    if not files:
        raise SystemExit(f"no successful (or on-policy labelled) episodes found in {list(folders)}")
    return files


def episode_arrays(path: str) -> EpisodeArrays:
    """One episode file as the arrays training reads."""
    from .dataset import read_episode

    e = read_episode(path)
    assert e.wrist_rgb is not None and e.ee_pose is not None  # read_episode loads every field by default
    assert e.gripper is not None and e.actions is not None
    i = e.intrinsics
    return EpisodeArrays(
        e.wrist_rgb,
        e.depth,
        e.ee_pose,
        e.gripper,
        e.actions,
        (i["fx"], i["fy"], i["cx"], i["cy"], int(i["width"]), int(i["height"])),
        e.hand_to_camera,
        e.instruction,
        e.action_chunks,
    )


def episode_actions(files: Sequence[str]) -> np.ndarray:
    """The actions of these episodes, concatenated [sum T, 7], read without their frames (the statistics)."""
    from .dataset import read_episode

    return np.concatenate([np.asarray(read_episode(f, fields=["actions"]).actions) for f in files])


def load_dataset(folders: Sequence[str], max_episodes: int = 0) -> list[EpisodeArrays]:
    """Every trainable episode of `folders` (`trainable_files`), as `EpisodeArrays`, all in memory at once: for
    a whole dataset that is all frames twice over once prepared; `atlasvla train` prepares file by file instead."""
    return [episode_arrays(f) for f in trainable_files(folders, max_episodes)]


def lr_at(step: int, total: int, base: float, warmup: int) -> float:
    """The LR of optimizer step `step` of `total`: linear warmup over `warmup` steps, then cosine to 0.1 x base."""
    if step < warmup:
        return base * (step + 1) / warmup
    t = (step - warmup) / max(1, total - warmup)
    return base * (0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * min(1.0, t))))


def rewarmed_lr_at(step: int, start: int, total: int, base: float, warmup: int) -> float:
    """The LR of a run continued at step `start` with a fresh optimizer: `lr_at`'s schedule, reached by a new
    linear warmup over `warmup` steps from `start` (the step `start` itself at lr_at / warmup)."""
    lr = lr_at(step, total, base, warmup)
    return lr * min(1.0, (step - start + 1) / warmup) if warmup > 0 else lr


def set_lr(opt: torch.optim.Optimizer, lr: float) -> None:
    """Every parameter group at `lr` times its "lr_mult" (1 if it has none)."""
    for g in opt.param_groups:
        g["lr"] = lr * g.get("lr_mult", 1.0)


def save_loss_curve(losses: Sequence[float], path: Path) -> None:
    """The per-step losses (and a running mean) as a log-scale PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.5))
    ax.plot(losses, lw=0.6, alpha=0.5, label="loss")
    if len(losses) >= 10:
        k = max(5, len(losses) // 30)
        ax.plot(
            np.arange(k - 1, len(losses)), np.convolve(losses, np.ones(k) / k, "valid"), lw=1.5, label=f"mean of {k}"
        )
    ax.set_xlabel("optimizer step")
    ax.set_ylabel("diffusion + depth loss")
    ax.set_yscale("log")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


@dataclass
class Progress:
    """Where a run stands: optimizer steps done and the loss of each."""

    step: int = 0
    losses: list[float] = field(default_factory=list)


@dataclass(frozen=True)
class RunFolder:
    """A training run's output folder; `state_name` is the file of its train state."""

    path: Path
    state_name: str

    @property
    def state_path(self) -> Path:
        return self.path / self.state_name

    def can_resume(self) -> bool:
        return self.state_path.is_file()

    def resume(self, opt: torch.optim.Optimizer) -> Progress:
        """Load the optimizer state saved by `save` into `opt`; returns the saved progress."""
        st = torch.load(self.state_path, map_location="cpu", weights_only=True)
        opt.load_state_dict(st["optimizer"])
        return Progress(int(st["step"]), [float(x) for x in st["losses"]])

    def save(
        self,
        model: torch.nn.Module,
        cfg: AtlasConfig,
        stats: ActionStats,
        meta: dict[str, Any],
        opt: torch.optim.Optimizer,
        progress: Progress,
    ) -> None:
        """Checkpoint, train state (atomically replaced), losses.json and loss_curve.png."""
        save_checkpoint(self.path, model, cfg, stats, meta)
        tmp = self.path / (self.state_name + ".tmp")
        torch.save({"optimizer": opt.state_dict(), "step": progress.step, "losses": progress.losses}, tmp)
        tmp.replace(self.state_path)
        (self.path / "losses.json").write_text(json.dumps([round(x, 6) for x in progress.losses]))
        save_loss_curve(progress.losses, self.path / "loss_curve.png")


def progress_line(event: str, step: int, total: int, **fields: Any) -> str:
    """One JSON line for logs of background runs (`--no-progress`): the event ("start", "saved"), the optimizer
    step reached of `total`, and `fields` (floats rounded to 6 significant digits)."""
    rec: dict[str, Any] = {"event": event, "step": step, "steps": total}
    for k, v in fields.items():
        rec[k] = float(f"{v:.6g}") if isinstance(v, float) else v
    return json.dumps(rec)


def is_save_step(step: int, every: int, total: int) -> bool:
    """Whether the run saves after optimizer step `step` (1-based): every `every` steps (never between, for
    `every` <= 0) and at the end."""
    return (every > 0 and step % every == 0) or step == total
