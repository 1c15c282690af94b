"""`atlasvla train-expert`: a second training stage that fits the action expert on cached conditions.

    atlasvla train-expert --init-from runs/ckpt --data data/pick-place --out runs/ckpt-expert --steps 3000

In `atlasvla train` every optimizer step rolls the whole perception stack (vision, backbone, both
memories) through whole-episode clips, so within a CPU budget the DiT sees each demonstration step
only a few times. The conditions the DiT reads, (C_ego, C_world) of Eq. 8-9, are only [N, d] each
per step. This stage freezes everything that produces them, rolls every demonstration through the
frozen model once (teacher-forced from the anchored first frame, memories carried exactly as online,
eval mode as at inference), keeps (C_ego_t, C_world_t, target chunk_t, subgoal_t) of every step in
memory, and then trains only the DiT denoiser (and the subgoal head, config `subgoal_loss_weight`)
on random mini-batches of those steps. The loss is the same L_act (condition dropout, the subgoal
condition dropped with it) plus the subgoal term.

The encoder's weights stay the parent checkpoint's, so on a demonstration's frames the served policy
computes exactly the cached conditions.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from atlasvla.model.network import AtlasVLA

from .clips import PreparedEpisode, collate_clips, prepare_episode
from .config import ExpertTrainConfig, add_expert_arguments
from .loop import Progress, RunFolder, episode_arrays, is_save_step, lr_at, progress_line, set_lr, trainable_files

TRAIN_STATE = "expert_train_state.pt"  # optimizer + progress (training/loop.py)


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_expert_arguments(p)


@dataclass
class ConditionCache:
    """Every demonstration step's conditioning, from a frozen model (N cached steps)."""

    ego: torch.Tensor  # C_ego   [N, n_q, d]  (Eq. 8)
    world: torch.Tensor  # C_world [N, n_q, d]  (Eq. 9)
    targets: torch.Tensor  # [N, chunk, A] normalised action chunk of the step
    subgoal: torch.Tensor  # [N, 4] next-subgoal offset + valid flag (training.subgoal_targets)
    episode: torch.Tensor  # long [N] index of the episode in the prepared list
    step: torch.Tensor  # long [N] environment step within it

    def __len__(self) -> int:
        return int(self.ego.shape[0])


@torch.no_grad()
def cache_conditions(
    model: AtlasVLA,
    prepared: list[PreparedEpisode],
    batch: int = 16,
    progress: Callable[[int], Any] | None = None,
) -> ConditionCache:
    """Roll each prepared episode (clips.prepare_episode) through `model.observe` from its first,
    anchored frame with memories carried step to step, in eval mode (sensor depth, as at inference),
    `batch` episodes at a time. Returns the conditions of every real step (padding excluded)."""
    was_training = model.training
    model.eval()
    dev = next(model.parameters()).device
    cfg = model.cfg
    cols: dict[str, list[torch.Tensor]] = {k: [] for k in ("ego", "world", "targets", "subgoal", "episode", "step")}
    try:
        for i0 in range(0, len(prepared), batch):
            grp = prepared[i0 : i0 + batch]
            T = max(p["rgb"].shape[0] for p in grp)
            clip = collate_clips(grp, T, cfg)
            mem = model.empty_memory(len(grp), dev)
            for t in range(T):
                act = clip.active[:, t]
                cond, mem, _ = model.observe(mem, clip.step_batch(t, dev, t), active=act.to(dev))
                idx = act.nonzero()[:, 0]  # real steps only
                on_dev = idx.to(dev)
                cols["ego"].append(cond.ego[on_dev].cpu())
                cols["world"].append(cond.world[on_dev].cpu())
                cols["targets"].append(clip.targets[idx, t])
                cols["subgoal"].append(clip.subgoal[idx, t])
                cols["episode"].append(idx + i0)
                cols["step"].append(torch.full((len(idx),), t, dtype=torch.long))
            if progress is not None:
                progress(min(i0 + batch, len(prepared)))
    finally:
        model.train(was_training)
    return ConditionCache(**{k: torch.cat(v) for k, v in cols.items()})


def expert_parameters(model: AtlasVLA, train_subgoal: bool = True) -> list[torch.nn.Parameter]:
    """What this stage trains: the DiT denoiser (with its subgoal-condition MLP) and, optionally,
    the subgoal head. Everything else stays frozen, the learned null conditions included (under
    the w/o world ablation `null_world` IS C_world, so it belongs to the encoder side)."""
    params = list(model.denoiser.parameters())
    if train_subgoal and model.subgoal_head is not None:
        params += list(model.subgoal_head.parameters())
    return params


def expert_loss(
    model: AtlasVLA,
    cache: ConditionCache,
    idx: torch.Tensor,
    generator: torch.Generator | None = None,
    train_subgoal: bool = True,
) -> tuple[torch.Tensor, dict[str, float]]:
    """L_act on cached steps `idx` (condition dropout and the subgoal condition as in
    AtlasVLA.diffusion_loss) plus, with a subgoal head, subgoal_loss_weight x its MSE."""
    from atlasvla.model.network import Conditions

    dev = next(model.parameters()).device
    cond = Conditions(cache.ego[idx].to(dev), cache.world[idx].to(dev))
    l_diff = model.diffusion_loss(cond, cache.targets[idx].to(dev), generator)
    loss, parts = l_diff, {"diffusion": float(l_diff.detach())}
    if train_subgoal and model.subgoal_head is not None:
        l_sub = model.subgoal_loss(cond, cache.subgoal[idx].to(dev))
        loss = loss + model.cfg.subgoal_loss_weight * l_sub
        parts["subgoal"] = float(l_sub.detach())
    return loss, parts


def train_expert(tc: ExpertTrainConfig) -> dict[str, Any]:
    """Run `atlasvla train-expert`; returns the summary it prints."""
    from atlasvla.model.checkpoint import load_weights, read_config

    torch.set_num_threads(max(1, tc.threads))
    run_dir = RunFolder(Path(tc.out), TRAIN_STATE)
    resume = tc.resume and run_dir.can_resume()
    src = run_dir.path if resume else Path(tc.init_from)
    if resume:  # the run continues from its own folder: --init-from must still name the parent it started from
        done = json.loads((run_dir.path / "meta.json").read_text())
        parent = done.get("parent")
        if parent is not None and Path(parent) != Path(tc.init_from):
            raise SystemExit(
                f"--init-from {tc.init_from} is not the parent {parent} that {run_dir.path} was started from"
            )
        if int(done.get("step", 0)) >= tc.steps:  # nothing left to train: skip caching the conditions
            return {"steps": int(done["step"]), "final_loss": done.get("final_loss"), "out": str(run_dir.path)}
    cfg, stats = read_config(src)
    if tc.subgoal_final and not cfg.subgoal_final:  # a training-target option: the network is unchanged
        cfg = cfg.replace(subgoal_final=True)
    if tc.cfg_joint_dropout is not None:  # a training option too (AtlasVLA.condition_dropout)
        cfg = cfg.replace(cfg_joint_dropout=tc.cfg_joint_dropout)
    model = AtlasVLA(cfg)
    load_weights(src, model)

    log = (lambda m: print(m, file=sys.stderr, flush=True)) if tc.progress else print
    t0 = time.time()
    prepared = [prepare_episode(episode_arrays(f), cfg, stats) for f in trainable_files(tc.data, tc.max_episodes)]
    cache = cache_conditions(
        model,
        prepared,
        tc.cache_batch,
        progress=(lambda n: log(f"  cached {n}/{len(prepared)} episodes")) if tc.progress else None,
    )
    cache_s = time.time() - t0
    log(f"cached the conditions of {len(cache)} steps from {len(prepared)} episodes in {cache_s:.0f} s")

    for p in model.parameters():
        p.requires_grad_(False)
    params = expert_parameters(model, tc.train_subgoal)
    for p in params:
        p.requires_grad_(True)
    opt = torch.optim.AdamW(params, lr=tc.lr, weight_decay=tc.weight_decay)
    progress = run_dir.resume(opt) if resume else Progress()
    start, losses = progress.step, progress.losses
    gen = torch.Generator().manual_seed(tc.seed * 7 + 1 + start)
    bar = None
    if tc.progress:
        from tqdm import tqdm

        bar = tqdm(total=tc.steps, initial=start, desc="train-expert", dynamic_ncols=True)
    model.train()
    t_start = time.time()
    if bar is None:
        print(progress_line("start", start, tc.steps, cached_steps=len(cache), cache_s=cache_s), flush=True)
    parts: dict[str, float] = {}
    trained = "denoiser" + ("+subgoal_head" if tc.train_subgoal and model.subgoal_head is not None else "")
    for step in range(start, tc.steps):
        lr = lr_at(step, tc.steps, tc.lr, tc.warmup)
        set_lr(opt, lr)
        idx = torch.randint(0, len(cache), (min(tc.batch, len(cache)),), generator=gen)
        loss, parts = expert_loss(model, cache, idx, gen, tc.train_subgoal)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, tc.clip_grad)
        opt.step()
        losses.append(float(loss.detach()))
        progress.step = step + 1
        if bar is not None:
            bar.update(1)
            bar.set_postfix(loss=f"{np.mean(losses[-50:]):.4f}", lr=f"{lr:.1e}")
        if is_save_step(step + 1, tc.save_every, tc.steps):
            meta = {
                "command": "atlasvla train-expert "
                + " ".join(sys.argv[2:] if sys.argv[1:2] == ["train-expert"] else sys.argv[1:]),
                "stage": "expert",
                "parent": tc.init_from,
                "data": list(tc.data),
                "episodes": len(prepared),
                "cached_steps": len(cache),
                "seed": tc.seed,
                "step": progress.step,
                "batch": tc.batch,
                "lr": tc.lr,
                "trained": trained,
                "ablations": cfg.ablations(),
                "final_loss": float(np.mean(losses[-50:])),
                "final_parts": {k: round(v, 6) for k, v in parts.items()},
                "cache_seconds": round(cache_s, 1),
                "train_seconds_this_run": round(time.time() - t_start, 1),
            }
            run_dir.save(model, cfg, stats, meta, opt, progress)
            if bar is None:
                elapsed = time.time() - t_start
                loss_now = float(np.mean(losses[-50:]))
                rate = elapsed / (step + 1 - start)
                print(
                    progress_line(
                        "saved", step + 1, tc.steps, loss=loss_now, lr=lr, s_per_step=rate, out=str(run_dir.path)
                    ),
                    flush=True,
                )
    if bar is not None:
        bar.close()
    return {
        "steps": tc.steps,
        "cached_steps": len(cache),
        "final_loss": float(np.mean(losses[-50:])) if losses else None,
        "out": str(run_dir.path),
    }


def run(args: argparse.Namespace) -> int:
    print(json.dumps(train_expert(ExpertTrainConfig.from_args(args))))
    return 0
