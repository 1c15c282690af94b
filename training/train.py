"""`atlasvla train`: train a policy on a demonstration dataset (HDF5 episodes, see training/dataset.py).

    atlasvla train --data data/pick-place --preset tiny --out runs/ckpt --steps 400
    torchrun --nproc-per-node 2 -m atlasvla.training.train --data ... --out ...   (DDP, gloo on CPU / NCCL on GPU)

Every clip starts at an episode's first frame (the anchored frame) and runs to the episode's end, so
the ego bank consolidates (episodes are longer than L) exactly as it does online. Memories are
rolled out step by step; the diffusion loss is taken at `--loss-steps` random steps of each clip.
AdamW, cosine LR with warmup, gradient clipping, periodic checkpoints and `--resume` (training/loop.py),
a tqdm bar with the loss and a loss curve PNG beside the checkpoint.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch

from atlasvla.model.config import AtlasConfig, get_preset
from atlasvla.model.network import AtlasVLA
from atlasvla.model.normalize import ActionStats

from .clips import PreparedEpisode, clip_loss, collate_clips, conditioning_probe, param_groups, prepare_episode
from .config import TrainConfig, add_train_arguments, parse_overrides
from .loop import (
    Progress,
    RunFolder,
    episode_actions,
    episode_arrays,
    is_save_step,
    lr_at,
    progress_line,
    rewarmed_lr_at,
    set_lr,
    trainable_files,
)

TRAIN_STATE = "train_state.pt"  # optimizer + progress (training/loop.py)


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_train_arguments(p)


def _model_config(
    tc: TrainConfig, resume: bool, episodes_actions: Callable[[], np.ndarray]
) -> tuple[AtlasConfig, ActionStats]:
    """The network config and action statistics of the run: the run's own when resuming; else the
    warm start's (--init-from) or the preset's, with --set and --ablate applied, and statistics of
    the dataset's actions unless the warm start brings its own (and --stats-from-data does not ask for the data's)."""
    from atlasvla.model.checkpoint import read_config

    if resume:
        return read_config(tc.out)
    cfg, stats = read_config(tc.init_from) if tc.init_from else (get_preset(tc.preset), None)
    cfg = cfg.replace(**parse_overrides(tc.overrides, cfg)) if tc.overrides else cfg
    if tc.ablate:
        cfg = cfg.with_ablations(list(tc.ablate))
    if stats is None or tc.stats_from_data:
        stats = ActionStats.from_actions(episodes_actions())
    return cfg, stats


def train(tc: TrainConfig) -> dict[str, Any]:
    """Run `atlasvla train` (one process, or one rank of torchrun); returns the summary it prints."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    distributed = world > 1
    device = (
        torch.device("cuda", int(os.environ.get("LOCAL_RANK", "0")))
        if torch.cuda.is_available()
        else torch.device("cpu")
    )
    if distributed:
        import torch.distributed as dist

        dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
    torch.set_num_threads(max(1, tc.threads))
    run_dir = RunFolder(Path(tc.out), TRAIN_STATE)
    resume = tc.resume and run_dir.can_resume()
    if tc.start_step and not tc.init_from:
        raise SystemExit("--start-step continues from the weights of --init-from: give --init-from")
    if not 0 <= tc.start_step < tc.steps:
        raise SystemExit(f"--start-step must be in [0, --steps) = [0, {tc.steps}), got {tc.start_step}")

    t_load = time.time()
    files = trainable_files(tc.data, tc.max_episodes)
    cfg, stats = _model_config(tc, resume, lambda: episode_actions(files))
    # file by file: only the prepared frames stay (a whole dataset's raw frames beside them would double the
    # memory: 500 LIBERO demonstrations are ~6 GB prepared, per process)
    prepared = [prepare_episode(episode_arrays(f), cfg, stats) for f in files]

    torch.manual_seed(tc.seed)
    model = AtlasVLA(cfg).to(device).train()
    opt = torch.optim.AdamW(
        param_groups(model, tc.keypoint_lr_mult, tc.goal_lr_mult), lr=tc.lr, weight_decay=tc.weight_decay
    )
    progress = Progress()
    if tc.init_from and not resume:
        from atlasvla.model.checkpoint import load_weights_for_finetuning

        fresh = load_weights_for_finetuning(tc.init_from, model)
        if rank == 0:
            print(
                f"initialised from {tc.init_from}; {len(fresh)} tensors start fresh: "
                f"{sorted({n.split('.')[0] for n in fresh})}",
                flush=True,
            )
    restarted: dict[str, Any] = {}  # a continued run's (--start-step) restarted_at step and restarted_from folder
    if tc.start_step and not resume:
        restarted = {"restarted_at": tc.start_step, "restarted_from": tc.init_from}
        earlier = Path(tc.init_from) / "losses.json"  # the losses of the steps before, when the folder has them
        progress = Progress(
            tc.start_step, json.loads(earlier.read_text())[: tc.start_step] if earlier.is_file() else []
        )
    if resume:
        from atlasvla.model.checkpoint import load_weights

        load_weights(run_dir.path, model)
        progress = run_dir.resume(opt)
        before = json.loads((run_dir.path / "meta.json").read_text())
        restarted = {k: before[k] for k in ("restarted_at", "restarted_from") if k in before}
    start, losses = progress.step, progress.losses
    net: torch.nn.Module = model
    if distributed:
        from torch.nn.parallel import DistributedDataParallel as DDP

        # DDP broadcasts rank 0's weights at construction. Some parameters receive no gradient in a
        # step: those of ablated paths (e.g. the DiT's world attention) and, always, the key biases of
        # the retrieval attention, which the absorbed form never reads (softmax is invariant to the
        # per-query constant q.b_k they add). Hence find_unused_parameters.
        net = DDP(model, find_unused_parameters=True)

    rng = np.random.default_rng(tc.seed * 1000 + rank + start)
    gen = torch.Generator().manual_seed(tc.seed * 7 + rank + start)
    bar = None
    if rank == 0 and tc.progress:
        from tqdm import tqdm

        bar = tqdm(total=tc.steps, initial=start, desc="train", dynamic_ncols=True)
    t_start = time.time()
    if rank == 0 and bar is None:
        print(progress_line("start", start, tc.steps, episodes=len(files), load_s=t_start - t_load), flush=True)
    stopped = False
    for step in range(start, tc.steps):
        if restarted:
            lr = rewarmed_lr_at(step, int(restarted["restarted_at"]), tc.steps, tc.lr, tc.warmup)
        else:
            lr = lr_at(step, tc.steps, tc.lr, tc.warmup)
        set_lr(opt, lr)
        idx = rng.choice(len(prepared), size=min(tc.batch, len(prepared)), replace=False)
        T = max(prepared[i]["rgb"].shape[0] for i in idx)
        if tc.max_clip:
            T = min(T, tc.max_clip)
        clip = collate_clips([prepared[i] for i in idx], T, cfg)
        k = T if tc.loss_steps <= 0 else min(tc.loss_steps, T)
        loss_steps = set(rng.choice(T, size=k, replace=False).tolist())
        opt.zero_grad(set_to_none=True)
        loss, parts, _ = clip_loss(
            model, clip, generator=gen, backward=True, loss_steps=loss_steps, net=net, repeats=tc.diffusion_repeats
        )
        torch.nn.utils.clip_grad_norm_(model.parameters(), tc.clip_grad)
        opt.step()
        if distributed:
            t = torch.tensor([loss])
            torch.distributed.all_reduce(t)
            loss = float(t) / world
        losses.append(loss)
        progress.step = step + 1
        if bar is not None:
            bar.update(1)
            bar.set_postfix(loss=f"{np.mean(losses[-20:]):.4f}", lr=f"{lr:.1e}")
        if rank == 0 and is_save_step(step + 1, tc.save_every, tc.steps):
            meta = _meta(tc, cfg.ablations(), progress, time.time() - t_start, len(files), restarted)
            run_dir.save(model, cfg, stats, meta, opt, progress)
            if bar is None:
                elapsed = time.time() - t_start
                print(
                    progress_line(
                        "saved",
                        step + 1,
                        tc.steps,
                        loss=float(np.mean(losses[-20:])),
                        lr=lr,
                        s_per_step=elapsed / (step + 1 - start),
                        out=str(run_dir.path),
                    ),
                    flush=True,
                )
            if tc.probe_episodes > 0:
                _probe(
                    run_dir.path,
                    model,
                    prepared,
                    stats,
                    step + 1,
                    tc.probe_episodes,
                    bar.write if bar is not None else print,
                )
        if is_save_step(step + 1, tc.save_every, tc.steps) and step + 1 < tc.steps and tc.stop_after_minutes > 0:
            stopped = _out_of_time(tc, start, step + 1, time.time() - t_start, distributed)
            if stopped:
                break
    if bar is not None:
        bar.close()
    if distributed:
        torch.distributed.barrier()
        torch.distributed.destroy_process_group()
    return {
        "steps": tc.steps,
        "step": progress.step,
        "stopped_for_time": stopped,
        "final_loss": float(np.mean(losses[-20:])) if losses else None,
        "out": str(run_dir.path),
    }


def _out_of_time(tc: TrainConfig, start: int, done: int, elapsed: float, distributed: bool) -> bool:
    """At a save point: whether the next one would end past --stop-after-minutes, at this run's pace so far.
    Every rank stops at the same step (the latest estimate of any rank decides)."""
    nxt = min(tc.steps, (done // tc.save_every + 1) * tc.save_every) if tc.save_every > 0 else tc.steps
    late = elapsed + elapsed / (done - start) * (nxt - done) > tc.stop_after_minutes * 60
    if distributed:
        flag = torch.tensor([1.0 if late else 0.0])
        torch.distributed.all_reduce(flag, op=torch.distributed.ReduceOp.MAX)
        late = bool(flag.item())
    return late


def _probe(
    out: Path,
    model: AtlasVLA,
    prepared: list[PreparedEpisode],
    stats: ActionStats,
    step: int,
    n: int,
    say: Callable[[str], Any],
) -> None:
    """Append the conditioning probe (clips.conditioning_probe) to probe.jsonl beside the checkpoint."""
    # the layouts are spread over the dataset (every k-th episode), so they differ
    stride = max(1, len(prepared) // n)
    res = {
        "step": step,
        **{k: round(v, 5) for k, v in conditioning_probe(model, prepared[::stride][:n], stats).items()},
    }
    with open(out / "probe.jsonl", "a") as f:
        f.write(json.dumps(res) + "\n")
    msg = (
        f"probe @ {step}: first-chunk xy std pred {res['pred_std_x']:.4f},{res['pred_std_y']:.4f} "
        f"demo {res['demo_std_x']:.4f},{res['demo_std_y']:.4f} corr {res['corr_x']:.2f},{res['corr_y']:.2f} "
        f"err {res['abs_err_m']:.4f} m"
    )
    if "subgoal_err_m" in res:
        msg += f"; grasp subgoal err {res['subgoal_err_m']:.4f} m (constant guess {res['subgoal_spread_m']:.4f})"
    say(msg)


def _command_line() -> str:
    """The command that is training, as a user would type it (`atlasvla train ...` or torchrun)."""
    argv = sys.argv[1:]
    if argv[:1] == ["train"]:  # atlasvla train ...
        return "atlasvla " + " ".join(argv)
    world = int(os.environ.get("WORLD_SIZE", "1"))  # python -m / torchrun -m atlasvla.training.train ...
    launcher = f"torchrun --standalone --nproc-per-node {world} -m" if world > 1 else "python -m"
    return f"{launcher} atlasvla.training.train " + " ".join(argv)


def _meta(
    tc: TrainConfig,
    ablations: list[str],
    progress: Progress,
    seconds: float,
    n_eps: int,
    restarted: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """The checkpoint's meta.json: how it was trained (`restarted`: the step a run went on from weights
    without their train state, with a new warmup, and that folder: --start-step)."""
    return {
        "command": _command_line(),
        "data": list(tc.data),
        "episodes": n_eps,
        "seed": tc.seed,
        "step": progress.step,
        "batch": tc.batch,
        "loss_steps": tc.loss_steps,
        "diffusion_repeats": tc.diffusion_repeats,
        "lr": tc.lr,
        "ablations": ablations,
        "final_loss": float(np.mean(progress.losses[-20:])),
        "train_seconds_this_run": round(seconds, 1),
        "world_size": int(os.environ.get("WORLD_SIZE", "1")),
        **(restarted or {}),
    }


def run(args: argparse.Namespace) -> int:
    res = train(TrainConfig.from_args(args))
    if int(os.environ.get("RANK", "0")) == 0:
        print(json.dumps(res))
    return 0


if __name__ == "__main__":  # torchrun -m atlasvla.training.train ...
    parser = argparse.ArgumentParser(prog="atlasvla train")
    add_arguments(parser)
    raise SystemExit(run(parser.parse_args()))
