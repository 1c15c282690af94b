"""`atlasvla train`: train a policy on a demonstration dataset (HDF5 episodes, see model/dataset.py).

    atlasvla train --data data/pick-place --preset tiny --out runs/ckpt --steps 400
    torchrun --nproc-per-node 2 -m atlasvla.training.train --data ... --out ...   (DDP, gloo on CPU / NCCL on GPU)

Every clip starts at an episode's first frame (the anchored frame) and runs to the episode's end, so
the ego bank consolidates (episodes are longer than L) exactly as it does online. Memories are
rolled out step by step; the diffusion loss is taken at `--loss-steps` random steps of each clip.
AdamW, cosine LR with warmup, gradient clipping, periodic checkpoints and `--resume`, a tqdm bar
with the loss and a loss curve PNG beside the checkpoint.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch

from atlasvla.model.config import ABLATIONS, get_preset
from atlasvla.model.normalize import ActionStats

TRAIN_STATE = "train_state.pt"  # optimizer + progress, our own file: loaded with weights_only=True


def _positive_int(text: str) -> int:
    v = int(text)
    if v < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {v}")
    return v


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data", action="append", required=True, help="dataset folder (repeatable)")
    p.add_argument("--preset", default="tiny")
    p.add_argument("--out", required=True, help="checkpoint folder to write")
    p.add_argument("--steps", type=int, default=400, help="optimizer steps")
    p.add_argument("--batch", type=int, default=8, help="episodes per step (per process)")
    p.add_argument("--loss-steps", type=int, default=0, help="steps of each clip that carry the loss (0 = every step)")
    p.add_argument(
        "--diffusion-repeats",
        type=_positive_int,
        default=1,
        help="noise draws per observation in the diffusion loss (observe runs once)",
    )
    p.add_argument("--max-clip", type=int, default=0, help="cap clip length (0 = whole episodes)")
    p.add_argument("--lr", type=float, default=5e-4)
    p.add_argument("--weight-decay", type=float, default=0.01)
    p.add_argument(
        "--keypoint-lr-mult", type=float, default=10.0, help="LR multiplier of the keypoint stem (config.keypoints > 0)"
    )
    p.add_argument(
        "--goal-lr-mult",
        type=float,
        default=10.0,
        help="LR multiplier of the denoiser's subgoal-condition MLP (config.subgoal_cond)",
    )
    p.add_argument("--warmup", type=int, default=20)
    p.add_argument("--clip-grad", type=float, default=1.0)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--ablate", action="append", default=[], choices=list(ABLATIONS))
    p.add_argument("--threads", type=int, default=2, help="torch threads per process")
    p.add_argument("--save-every", type=int, default=100)
    p.add_argument("--resume", action="store_true", help="continue from --out if it holds a train state")
    p.add_argument(
        "--init-from",
        default="",
        metavar="CKPT",
        help="warm start from a checkpoint folder: its config (plus --set / --ablate) and action "
        "normalisation, its weights; modules it lacks start fresh (new optimizer and schedule)",
    )
    p.add_argument("--max-episodes", type=int, default=0, help="use at most N episodes per dataset (0 = all)")
    p.add_argument(
        "--probe-episodes",
        type=int,
        default=16,
        help="at each save, log how much the first chunk depends on the first frame (0 = off)",
    )
    p.add_argument("--no-progress", action="store_true")
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="FIELD=VALUE",
        help="override a config field of the preset (e.g. --set image_size=128)",
    )


def _parse_overrides(items: list[str], cfg) -> dict:
    out = {}
    for it in items:
        k, _, v = it.partition("=")
        cur = getattr(cfg, k)
        out[k] = (v.lower() in ("1", "true", "yes")) if isinstance(cur, bool) else type(cur)(v)
    return out


def load_dataset(folders: list[str], max_episodes: int = 0):
    from .clips import EpisodeArrays
    from .dataset import list_episodes, read_episode

    eps = []
    for folder in folders:
        files = list_episodes(folder, trainable_only=True)  # demonstrations + on-policy (DAgger) episodes
        if max_episodes:
            files = files[:max_episodes]
        for f in files:
            e = read_episode(f)
            i = e.intrinsics
            eps.append(
                EpisodeArrays(
                    e.wrist_rgb,
                    e.depth,
                    e.ee_pose,
                    e.gripper,
                    e.actions,
                    (i["fx"], i["fy"], i["cx"], i["cy"], int(i["width"]), int(i["height"])),
                    e.hand_to_camera,
                    e.instruction,
                )
            )
    if not eps:
        raise SystemExit(f"no successful (or on-policy labelled) episodes found in {folders}")
    return eps


def _lr_at(step: int, total: int, base: float, warmup: int) -> float:
    if step < warmup:
        return base * (step + 1) / warmup
    t = (step - warmup) / max(1, total - warmup)
    return base * (0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * min(1.0, t))))


def save_loss_curve(losses: list[float], path: Path) -> None:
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


def train(args: argparse.Namespace) -> dict:
    from atlasvla.model.checkpoint import read_config
    from atlasvla.model.network import AtlasVLA

    from .clips import clip_loss, collate_clips, param_groups, prepare_episode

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
    torch.set_num_threads(max(1, args.threads))
    out = Path(args.out)
    resume = args.resume and (out / TRAIN_STATE).is_file()

    episodes = load_dataset(args.data, args.max_episodes)
    if resume:
        cfg, stats = read_config(out)
    else:  # a warm start keeps the checkpoint's config and normalisation; --set / --ablate apply to both
        cfg, stats = read_config(args.init_from) if args.init_from else (get_preset(args.preset), None)
        cfg = cfg.replace(**_parse_overrides(args.set, cfg)) if args.set else cfg
        if args.ablate:
            cfg = cfg.with_ablations(args.ablate)
        if stats is None:
            stats = ActionStats.from_actions(np.concatenate([e.actions for e in episodes]))
    prepared = [prepare_episode(e, cfg, stats) for e in episodes]

    torch.manual_seed(args.seed)
    model = AtlasVLA(cfg).to(device).train()
    opt = torch.optim.AdamW(
        param_groups(model, args.keypoint_lr_mult, args.goal_lr_mult), lr=args.lr, weight_decay=args.weight_decay
    )
    start, losses = 0, []
    if args.init_from and not resume:
        from atlasvla.model.checkpoint import load_weights_for_finetuning

        fresh = load_weights_for_finetuning(args.init_from, model)
        if rank == 0:
            print(
                f"initialised from {args.init_from}; {len(fresh)} tensors start fresh: "
                f"{sorted({n.split('.')[0] for n in fresh})}",
                flush=True,
            )
    if resume:
        from atlasvla.model.checkpoint import load_weights

        load_weights(out, model)
        st = torch.load(out / TRAIN_STATE, map_location="cpu", weights_only=True)
        opt.load_state_dict(st["optimizer"])
        start, losses = int(st["step"]), list(st["losses"])
    net = model
    if distributed:
        from torch.nn.parallel import DistributedDataParallel as DDP

        # DDP broadcasts rank 0's weights at construction. Some parameters receive no gradient in a
        # step: those of ablated paths (e.g. the DiT's world attention) and, always, the key biases of
        # the retrieval attention, which the absorbed form never reads (softmax is invariant to the
        # per-query constant q.b_k they add). Hence find_unused_parameters.
        net = DDP(model, find_unused_parameters=True)

    rng = np.random.default_rng(args.seed * 1000 + rank + start)
    gen = torch.Generator().manual_seed(args.seed * 7 + rank + start)
    bar = None
    if rank == 0 and not args.no_progress:
        from tqdm import tqdm

        bar = tqdm(total=args.steps, initial=start, desc="train", dynamic_ncols=True)
    t_start = time.time()
    for step in range(start, args.steps):
        lr = _lr_at(step, args.steps, args.lr, args.warmup)
        for g in opt.param_groups:
            g["lr"] = lr * g.get("lr_mult", 1.0)
        idx = rng.choice(len(prepared), size=min(args.batch, len(prepared)), replace=False)
        T = max(prepared[i]["rgb"].shape[0] for i in idx)
        if args.max_clip:
            T = min(T, args.max_clip)
        clip = collate_clips([prepared[i] for i in idx], T, cfg)
        k = T if args.loss_steps <= 0 else min(args.loss_steps, T)
        loss_steps = set(rng.choice(T, size=k, replace=False).tolist())
        opt.zero_grad(set_to_none=True)
        loss, parts, _ = clip_loss(
            model, clip, generator=gen, backward=True, loss_steps=loss_steps, net=net, repeats=args.diffusion_repeats
        )
        torch.nn.utils.clip_grad_norm_(model.parameters(), args.clip_grad)
        opt.step()
        if distributed:
            t = torch.tensor([loss])
            torch.distributed.all_reduce(t)
            loss = float(t) / world
        losses.append(loss)
        if bar is not None:
            bar.update(1)
            bar.set_postfix(loss=f"{np.mean(losses[-20:]):.4f}", lr=f"{lr:.1e}")
        if rank == 0 and ((step + 1) % args.save_every == 0 or step + 1 == args.steps):
            _save(out, model, cfg, stats, opt, step + 1, losses, args, time.time() - t_start, len(episodes))
            if args.probe_episodes > 0:
                _probe(out, model, prepared, stats, step + 1, args.probe_episodes, bar)
    if bar is not None:
        bar.close()
    if distributed:
        torch.distributed.barrier()
        torch.distributed.destroy_process_group()
    return {"steps": args.steps, "final_loss": float(np.mean(losses[-20:])) if losses else None, "out": str(out)}


def _probe(out: Path, model, prepared, stats, step: int, n: int, bar) -> None:
    """Append the conditioning probe (training.conditioning_probe) to probe.jsonl beside the checkpoint."""
    from .clips import conditioning_probe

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
    (bar.write if bar is not None else print)(msg)


def _command_line() -> str:
    """The command that is training, as a user would type it (`atlasvla train ...` or torchrun)."""
    argv = sys.argv[1:]
    if argv[:1] == ["train"]:  # atlasvla train ...
        return "atlasvla " + " ".join(argv)
    world = int(os.environ.get("WORLD_SIZE", "1"))  # python -m / torchrun -m atlasvla.training.train ...
    launcher = f"torchrun --standalone --nproc-per-node {world} -m" if world > 1 else "python -m"
    return f"{launcher} atlasvla.training.train " + " ".join(argv)


def _save(out: Path, model, cfg, stats, opt, step: int, losses: list[float], args, seconds: float, n_eps: int) -> None:
    from atlasvla.model.checkpoint import save_checkpoint

    meta = {
        "command": _command_line(),
        "data": args.data,
        "episodes": n_eps,
        "seed": args.seed,
        "step": step,
        "batch": args.batch,
        "loss_steps": args.loss_steps,
        "diffusion_repeats": args.diffusion_repeats,
        "lr": args.lr,
        "ablations": cfg.ablations(),
        "final_loss": float(np.mean(losses[-20:])),
        "train_seconds_this_run": round(seconds, 1),
        "world_size": int(os.environ.get("WORLD_SIZE", "1")),
    }
    save_checkpoint(out, model, cfg, stats, meta)
    torch.save({"optimizer": opt.state_dict(), "step": step, "losses": losses}, out / (TRAIN_STATE + ".tmp"))
    (out / (TRAIN_STATE + ".tmp")).replace(out / TRAIN_STATE)
    (out / "losses.json").write_text(json.dumps([round(x, 6) for x in losses]))
    save_loss_curve(losses, out / "loss_curve.png")


def run(args: argparse.Namespace) -> int:
    res = train(args)
    if int(os.environ.get("RANK", "0")) == 0:
        print(json.dumps(res))
    return 0


if __name__ == "__main__":  # torchrun -m atlasvla.training.train ...
    parser = argparse.ArgumentParser(prog="atlasvla train")
    add_arguments(parser)
    raise SystemExit(run(parser.parse_args()))
