"""`atlasvla train-expert`: a second training stage that fits the action expert on cached conditions.

    atlasvla train-expert --init-from runs/ckpt --data data/pick-place --out runs/ckpt-expert --steps 3000

Why (ours, not in the paper): in `atlasvla train` every optimizer step rolls the whole perception
stack (vision, backbone, both memories) through whole-episode clips, ~9.5 s a step for 8 episodes
under torchrun on two CPU cores; in the 280 steps of v4 (the only ones with the goal path) the DiT saw
each demonstration step ~11 times. In closed loop v4 closed the gripper 3-8 cm beside the cube even
when it was handed the true subgoal (benchmarks/bench_oracle_subgoal.py; the README's "Status"). The conditions the DiT reads,
(C_ego, C_world) of Eq. 8-9, are only [N=4, d] each per step. So this stage freezes everything that
produces them, rolls every demonstration through the frozen model ONCE (teacher-forced from the
anchored first frame, memories carried exactly as online, eval mode as at inference), keeps
(C_ego_t, C_world_t, target chunk_t, subgoal_t) for every step in memory (about 8 KB a step), and
then trains only the DiT denoiser (and the subgoal head, config `subgoal_loss_weight`) on random
mini-batches of those steps: 256 samples per step at ~0.3-0.5 s a step on one thread. The loss is the same
L_act (condition dropout, the subgoal condition dropped with it) plus the subgoal term.

The encoder's weights are bit-identical to the parent's (tested), so on a demonstration's frames the
served policy computes exactly the cached conditions (tested too).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

TRAIN_STATE = "expert_train_state.pt"  # our own file: loaded with weights_only=True


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--init-from",
        required=True,
        metavar="CKPT",
        help="checkpoint folder whose encoder is frozen and whose denoiser is fine-tuned",
    )
    p.add_argument("--data", action="append", required=True, help="dataset folder (repeatable)")
    p.add_argument("--out", required=True, help="checkpoint folder to write")
    p.add_argument("--steps", type=int, default=3000, help="optimizer steps")
    p.add_argument("--batch", type=int, default=256, help="cached steps per optimizer step")
    p.add_argument("--lr", type=float, default=3e-4)
    p.add_argument("--weight-decay", type=float, default=0.01)
    p.add_argument("--warmup", type=int, default=50)
    p.add_argument("--clip-grad", type=float, default=1.0)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=2, help="torch threads")
    p.add_argument("--cache-batch", type=int, default=16, help="episodes rolled through the encoder at once")
    p.add_argument("--max-episodes", type=int, default=0, help="use at most N episodes per dataset (0 = all)")
    p.add_argument(
        "--no-subgoal",
        action="store_true",
        help="leave the subgoal head frozen too (by default it trains on its own loss)",
    )
    p.add_argument(
        "--subgoal-final",
        action="store_true",
        help="regress where the demonstration ends after its last gripper event (config subgoal_final; "
        "recorded in the new checkpoint's config)",
    )
    p.add_argument("--save-every", type=int, default=500)
    p.add_argument("--resume", action="store_true", help="continue from --out if it holds a train state")
    p.add_argument("--no-progress", action="store_true")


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
def cache_conditions(model, prepared: list[dict], batch: int = 16, progress=None) -> ConditionCache:
    """Roll each prepared episode (training.prepare_episode) through `model.observe` from its first,
    anchored frame with memories carried step to step, in eval mode (sensor depth, as at inference),
    `batch` episodes at a time. Returns the conditions of every real step (padding excluded)."""
    from .clips import collate_clips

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
                cols["subgoal"].append(clip.subgoal[idx, t])  # collate_clips always fills it
                cols["episode"].append(idx + i0)
                cols["step"].append(torch.full((len(idx),), t, dtype=torch.long))
            if progress is not None:
                progress(min(i0 + batch, len(prepared)))
    finally:
        model.train(was_training)
    return ConditionCache(**{k: torch.cat(v) for k, v in cols.items()})


def expert_parameters(model, train_subgoal: bool = True) -> list[torch.nn.Parameter]:
    """What this stage trains: the DiT denoiser (with its subgoal-condition MLP) and, optionally,
    the subgoal head. Everything else stays frozen, the learned null conditions included (under
    the w/o world ablation `null_world` IS C_world, so it belongs to the encoder side)."""
    params = list(model.denoiser.parameters())
    if train_subgoal and model.subgoal_head is not None:
        params += list(model.subgoal_head.parameters())
    return params


def expert_loss(
    model,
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


def train_expert(args: argparse.Namespace) -> dict:
    from atlasvla.model.checkpoint import load_weights, read_config, save_checkpoint
    from atlasvla.model.network import AtlasVLA

    from .clips import prepare_episode
    from .train import _lr_at, load_dataset, save_loss_curve  # the same warmup + cosine schedule

    torch.set_num_threads(max(1, args.threads))
    out = Path(args.out)
    resume = args.resume and (out / TRAIN_STATE).is_file()
    src = out if resume else Path(args.init_from)
    if resume:  # the run continues from its own folder: --init-from must still name the parent it started from
        parent = json.loads((out / "meta.json").read_text()).get("parent")
        if parent is not None and Path(parent) != Path(args.init_from):
            raise SystemExit(f"--init-from {args.init_from} is not the parent {parent} that {out} was started from")
    cfg, stats = read_config(src)
    if args.subgoal_final and not cfg.subgoal_final:  # a training-target option: the network is unchanged
        cfg = cfg.replace(subgoal_final=True)
    model = AtlasVLA(cfg)
    load_weights(src, model)
    train_subgoal = not args.no_subgoal

    log = print if args.no_progress else (lambda m: print(m, file=sys.stderr, flush=True))
    t0 = time.time()
    episodes = load_dataset(args.data, args.max_episodes)
    prepared = [prepare_episode(e, cfg, stats) for e in episodes]
    cache = cache_conditions(
        model,
        prepared,
        args.cache_batch,
        progress=None if args.no_progress else (lambda n: log(f"  cached {n}/{len(prepared)} episodes")),
    )
    cache_s = time.time() - t0
    log(f"cached the conditions of {len(cache)} steps from {len(prepared)} episodes in {cache_s:.0f} s")

    for p in model.parameters():
        p.requires_grad_(False)
    params = expert_parameters(model, train_subgoal)
    for p in params:
        p.requires_grad_(True)
    opt = torch.optim.AdamW(params, lr=args.lr, weight_decay=args.weight_decay)
    start, losses = 0, []
    if resume:
        st = torch.load(out / TRAIN_STATE, map_location="cpu", weights_only=True)
        opt.load_state_dict(st["optimizer"])
        start, losses = int(st["step"]), list(st["losses"])
    gen = torch.Generator().manual_seed(args.seed * 7 + 1 + start)
    bar = None
    if not args.no_progress:
        from tqdm import tqdm

        bar = tqdm(total=args.steps, initial=start, desc="train-expert", dynamic_ncols=True)
    model.train()
    t_start = time.time()
    parts: dict[str, float] = {}
    for step in range(start, args.steps):
        lr = _lr_at(step, args.steps, args.lr, args.warmup)
        for g in opt.param_groups:
            g["lr"] = lr
        idx = torch.randint(0, len(cache), (min(args.batch, len(cache)),), generator=gen)
        loss, parts = expert_loss(model, cache, idx, gen, train_subgoal)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, args.clip_grad)
        opt.step()
        losses.append(float(loss.detach()))
        if bar is not None:
            bar.update(1)
            bar.set_postfix(loss=f"{np.mean(losses[-50:]):.4f}", lr=f"{lr:.1e}")
        if (step + 1) % args.save_every == 0 or step + 1 == args.steps:
            meta = {
                "command": "atlasvla train-expert "
                + " ".join(sys.argv[2:] if sys.argv[1:2] == ["train-expert"] else sys.argv[1:]),
                "stage": "expert",
                "parent": str(args.init_from),
                "data": args.data,
                "episodes": len(prepared),
                "cached_steps": len(cache),
                "seed": args.seed,
                "step": step + 1,
                "batch": args.batch,
                "lr": args.lr,
                "trained": "denoiser" + ("+subgoal_head" if train_subgoal and model.subgoal_head is not None else ""),
                "ablations": cfg.ablations(),
                "final_loss": float(np.mean(losses[-50:])),
                "final_parts": {k: round(v, 6) for k, v in parts.items()},
                "cache_seconds": round(cache_s, 1),
                "train_seconds_this_run": round(time.time() - t_start, 1),
            }
            model.eval()
            save_checkpoint(out, model, cfg, stats, meta)
            model.train()
            torch.save(
                {"optimizer": opt.state_dict(), "step": step + 1, "losses": losses}, out / (TRAIN_STATE + ".tmp")
            )
            (out / (TRAIN_STATE + ".tmp")).replace(out / TRAIN_STATE)
            (out / "losses.json").write_text(json.dumps([round(x, 6) for x in losses]))
            save_loss_curve(losses, out / "loss_curve.png")
    if bar is not None:
        bar.close()
    return {
        "steps": args.steps,
        "cached_steps": len(cache),
        "final_loss": float(np.mean(losses[-50:])) if losses else None,
        "out": str(out),
    }


def run(args: argparse.Namespace) -> int:
    print(json.dumps(train_expert(args)))
    return 0
