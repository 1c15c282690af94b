"""`atlasvla finetune`: fine-tune the `paper` preset from a local OpenVLA-7B folder on demonstration datasets.

    torchrun --standalone --nproc-per-node 8 -m atlasvla.training.finetune_paper \\
        --data data/libero --openvla /models/openvla-7b --out runs/paper        (training/recipes/finetune-paper.sh)

What it runs (the paper's Appendix: 8 GPUs, FSDP, global batch 256 = 32 x 8, peak LR 2e-5):

- the network: `get_preset("paper", openvla_weights=...)` with `--set` overrides; the towers, the projector and the
  LLaMA-2 backbone come from the OpenVLA folder (model/openvla.py), AtlasVLA's own modules start fresh.
- FSDP (`torch.distributed.fsdp.fully_shard`): one unit per LLaMA layer and one for the rest. With `--precision
  bf16` the LLaMA layers compute in bfloat16 (MixedPrecisionPolicy: bf16 parameters in the forward, float32
  gradient reduction, float32 output), the rest in float32; the sharded master weights and AdamW state are
  float32. Activation checkpointing recomputes each LLaMA layer in the backward pass (`--no-activation-checkpointing`
  turns it off). The vision towers are frozen (no gradient, eval mode always).
- a sample is one clip from an episode's first frame (the memories rolled out step by step, exactly as `atlasvla
  train` does, `training.clips.clip_loss`) with the diffusion loss at `--loss-steps` random steps. The global batch
  is per-device batch x world size x accumulation steps; the accumulation steps are derived and must be whole.
- AdamW (peak LR `--lr`, linear warmup, cosine decay to 10 %), gradient clipping, a checkpoint every `--save-every`
  steps (`model.safetensors` + config + normalisation + meta, what `AtlasPolicy.from_checkpoint` loads) and a
  sharded train state (model + optimizer, torch.distributed.checkpoint) for `--resume`.

Runs on a CPU as well (gloo; one process without torchrun), which the tests do with a tiny OpenVLA-layout folder.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist

from atlasvla.model.backbone import LlamaBackbone
from atlasvla.model.checkpoint import CONFIG, META, NORM, WEIGHTS, read_config
from atlasvla.model.config import AtlasConfig, get_preset
from atlasvla.model.network import AtlasVLA
from atlasvla.model.normalize import ActionStats

from .clips import clip_loss, collate_clips, prepare_episode
from .config import parse_overrides
from .loop import is_save_step, load_dataset, lr_at, set_lr

TRAIN_STATE = "train_state"  # torch.distributed.checkpoint folder (model + optimizer, sharded) + progress.json


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data", action="append", required=True, help="dataset folder (repeatable)")
    p.add_argument("--out", required=True, help="run folder: checkpoint, train state, losses")
    p.add_argument("--openvla", default="", help="local OpenVLA checkpoint folder (config openvla_weights)")
    p.add_argument("--set", action="append", default=[], dest="overrides", metavar="FIELD=VALUE")
    p.add_argument("--steps", type=int, default=10000, help="optimizer steps")
    p.add_argument("--global-batch", type=int, default=256, help="clips per optimizer step, all ranks together")
    p.add_argument("--batch", type=int, default=32, help="clips per forward pass on one rank")
    p.add_argument("--lr", type=float, default=2e-5, help="peak learning rate (Appendix)")
    p.add_argument("--warmup", type=int, default=200, help="linear warmup steps")
    p.add_argument("--weight-decay", type=float, default=0.0)
    p.add_argument("--clip-grad", type=float, default=1.0, help="gradient norm clip")
    p.add_argument("--loss-steps", type=int, default=4, help="steps of each clip that carry the loss")
    p.add_argument("--max-clip", type=int, default=0, help="cap on the clip length (0 = whole episodes)")
    p.add_argument("--diffusion-repeats", type=int, default=1, help="noise draws per observation")
    p.add_argument("--precision", choices=("bf16", "fp32"), default="bf16", help="compute of the LLaMA layers")
    p.add_argument("--no-activation-checkpointing", dest="activation_checkpointing", action="store_false")
    p.add_argument("--save-every", type=int, default=500)
    p.add_argument("--max-episodes", type=int, default=0, help="per dataset folder (0 = all)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads per process")
    p.add_argument("--resume", action="store_true", help="continue the run in --out from its train state")


def _init_distributed() -> tuple[int, int, torch.device]:
    """(rank, world size, device): torchrun's environment, else one process (an in-memory store, no port)."""
    cuda = torch.cuda.is_available()
    backend = "nccl" if cuda else "gloo"
    if "RANK" in os.environ:
        dist.init_process_group(backend)
    else:
        dist.init_process_group(backend, store=dist.HashStore(), rank=0, world_size=1)
    rank, world = dist.get_rank(), dist.get_world_size()
    device = torch.device("cuda", int(os.environ.get("LOCAL_RANK", "0"))) if cuda else torch.device("cpu")
    if cuda:
        torch.cuda.set_device(device)
    return rank, world, device


def accumulation_steps(global_batch: int, batch: int, world: int) -> int:
    """Micro-batches per optimizer step so that batch x world x steps = global_batch (SystemExit if not whole)."""
    if global_batch % (batch * world):
        raise SystemExit(f"--global-batch {global_batch} is not a multiple of --batch {batch} x {world} ranks")
    return global_batch // (batch * world)


def _config(a: argparse.Namespace, resume: bool, actions: Any) -> tuple[AtlasConfig, ActionStats]:
    if resume:
        return read_config(a.out)
    cfg = get_preset("paper")
    cfg = cfg.replace(**parse_overrides(tuple(a.overrides), cfg)) if a.overrides else cfg
    if a.openvla:
        cfg = cfg.replace(openvla_weights=str(Path(a.openvla).resolve()))
    if not cfg.openvla_weights:
        raise SystemExit("atlasvla finetune starts from OpenVLA: give --openvla DIR (a local OpenVLA-7B folder)")
    return cfg, ActionStats.from_actions(actions())


def shard(model: AtlasVLA, precision: str, device: torch.device) -> None:
    """FSDP2 over the ranks: one unit per LLaMA layer (bf16 compute with `precision` bf16), one for the rest."""
    from torch.distributed.fsdp import MixedPrecisionPolicy, fully_shard, register_fsdp_forward_method

    layers = getattr(model.backbone, "layers", None)
    if layers is not None:
        mp = MixedPrecisionPolicy(
            param_dtype=torch.bfloat16 if precision == "bf16" else None,
            reduce_dtype=torch.float32,
            output_dtype=torch.float32,
        )
        for layer in layers:
            fully_shard(layer, mp_policy=mp)
    fully_shard(model)
    register_fsdp_forward_method(model, "observe")  # clip_loss calls observe() for the steps without a loss


def _save(
    out: Path,
    model: AtlasVLA,
    opt: torch.optim.Optimizer,
    cfg: AtlasConfig,
    stats: ActionStats,
    meta: dict[str, Any],
    losses: list[float],
    rank: int,
) -> None:
    """The checkpoint (full weights, rank 0) and the sharded train state (every rank)."""
    import torch.distributed.checkpoint as dcp
    from safetensors.torch import save_file
    from torch.distributed.checkpoint.state_dict import StateDictOptions, get_model_state_dict, get_state_dict

    full = get_model_state_dict(model, options=StateDictOptions(full_state_dict=True, cpu_offload=True))
    msd, osd = get_state_dict(model, opt)
    dcp.save({"model": msd, "optim": osd}, checkpoint_id=str(out / TRAIN_STATE))
    if rank == 0:
        out.mkdir(parents=True, exist_ok=True)
        tmp = out / (WEIGHTS + ".tmp")
        tensors = {}
        for k, v in full.items():
            assert isinstance(v, torch.Tensor), k  # a model's state dict holds tensors only
            tensors[k] = v.contiguous()
        save_file(tensors, str(tmp), metadata={"format": "atlasvla", "preset": cfg.preset})
        tmp.replace(out / WEIGHTS)
        (out / CONFIG).write_text(cfg.to_json() + "\n")
        (out / NORM).write_text(json.dumps(stats.to_dict(), indent=2) + "\n")
        (out / META).write_text(json.dumps(meta, indent=2, sort_keys=True) + "\n")
        (out / "losses.json").write_text(json.dumps([round(x, 6) for x in losses]))
        (out / TRAIN_STATE / "progress.json").write_text(json.dumps({"step": meta["step"], "losses": losses}))
    dist.barrier()


def _resume(out: Path, model: AtlasVLA, opt: torch.optim.Optimizer) -> tuple[int, list[float]]:
    import torch.distributed.checkpoint as dcp
    from torch.distributed.checkpoint import DefaultLoadPlanner
    from torch.distributed.checkpoint.state_dict import get_state_dict, set_state_dict

    msd, osd = get_state_dict(model, opt)
    state: dict[str, Any] = {"model": msd, "optim": osd}
    # partial: parameters that never received a gradient (the retrieval key biases, see training/train.py) have
    # no saved optimizer state, and keep the empty one the template starts them with
    dcp.load(state, checkpoint_id=str(out / TRAIN_STATE), planner=DefaultLoadPlanner(allow_partial_load=True))
    set_state_dict(model, opt, model_state_dict=state["model"], optim_state_dict=state["optim"])
    progress = json.loads((out / TRAIN_STATE / "progress.json").read_text())
    return int(progress["step"]), [float(x) for x in progress["losses"]]


def finetune(a: argparse.Namespace) -> dict[str, Any]:
    rank, world, device = _init_distributed()
    try:
        return _finetune(a, rank, world, device)
    finally:
        dist.destroy_process_group()


def _finetune(a: argparse.Namespace, rank: int, world: int, device: torch.device) -> dict[str, Any]:
    torch.set_num_threads(max(1, a.threads))
    out = Path(a.out)
    resume = a.resume and (out / TRAIN_STATE / "progress.json").is_file()
    accum = accumulation_steps(a.global_batch, a.batch, world)
    episodes = load_dataset(a.data, a.max_episodes)
    cfg, stats = _config(a, resume, lambda: np.concatenate([e.actions for e in episodes]))
    prepared = [prepare_episode(e, cfg, stats) for e in episodes]

    torch.manual_seed(a.seed)  # the fresh modules start alike on every rank
    model = AtlasVLA(cfg)
    if isinstance(model.backbone, LlamaBackbone):
        model.backbone.activation_checkpointing = bool(a.activation_checkpointing)
    model.to(device).train()
    shard(model, a.precision, device)
    fsdp: Any = model  # now also an FSDPModule
    trainable = [p for p in model.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(trainable, lr=a.lr, weight_decay=a.weight_decay)
    start, losses = _resume(out, model, opt) if resume else (0, [])

    rng = np.random.default_rng(a.seed * 1000 + rank + start)
    gen = torch.Generator().manual_seed(a.seed * 7 + rank + start)
    t0 = time.time()
    for step in range(start, a.steps):
        lr = lr_at(step, a.steps, a.lr, a.warmup)
        set_lr(opt, lr)
        opt.zero_grad(set_to_none=True)
        loss = 0.0
        for micro in range(accum):
            fsdp.set_requires_gradient_sync(micro == accum - 1)  # reduce-scatter once per optimizer step
            idx = rng.choice(len(prepared), size=a.batch, replace=len(prepared) < a.batch)
            T = max(prepared[i]["rgb"].shape[0] for i in idx)
            T = min(T, a.max_clip) if a.max_clip else T
            clip = collate_clips([prepared[i] for i in idx], T, cfg)
            k = min(a.loss_steps, T) if a.loss_steps > 0 else T
            loss_steps = set(rng.choice(T, size=k, replace=False).tolist())
            part, _, _ = clip_loss(
                model, clip, generator=gen, backward=True, loss_steps=loss_steps, net=model, repeats=a.diffusion_repeats
            )
            loss += part / accum
        for p in trainable:  # the micro-batches' gradients were summed: their mean
            if p.grad is not None:
                p.grad.div_(accum)
        torch.nn.utils.clip_grad_norm_(trainable, a.clip_grad)
        opt.step()
        t = torch.tensor([loss], device=device)
        dist.all_reduce(t)
        losses.append(float(t) / world)
        if rank == 0:
            print(json.dumps({"step": step + 1, "loss": round(losses[-1], 6), "lr": lr}), flush=True)
        if is_save_step(step + 1, a.save_every, a.steps):
            meta = _meta(a, cfg, step + 1, losses, world, accum, time.time() - t0, len(episodes))
            _save(out, model, opt, cfg, stats, meta, losses, rank)
    return {"steps": a.steps, "final_loss": float(np.mean(losses[-20:])) if losses else None, "out": str(out)}


def _command_line(world: int) -> str:
    """The command that is training, as a user would type it (`atlasvla finetune ...` or torchrun)."""
    argv = sys.argv[1:]
    if argv[:1] == ["finetune"]:
        return "atlasvla " + " ".join(argv)
    launcher = f"torchrun --standalone --nproc-per-node {world} -m" if world > 1 else "python -m"
    return f"{launcher} atlasvla.training.finetune_paper " + " ".join(argv)


def _meta(
    a: argparse.Namespace,
    cfg: AtlasConfig,
    step: int,
    losses: list[float],
    world: int,
    accum: int,
    seconds: float,
    n_eps: int,
) -> dict[str, Any]:
    return {
        "stage": "finetune-paper",
        "command": _command_line(world),
        "data": list(a.data),
        "episodes": n_eps,
        "openvla_weights": cfg.openvla_weights,
        "step": step,
        "global_batch": a.global_batch,
        "batch": a.batch,
        "accumulation_steps": accum,
        "world_size": world,
        "lr": a.lr,
        "precision": a.precision,
        "activation_checkpointing": bool(a.activation_checkpointing),
        "loss_steps": a.loss_steps,
        "seed": a.seed,
        "final_loss": float(np.mean(losses[-20:])),
        "train_seconds_this_run": round(seconds, 1),
    }


def run(args: argparse.Namespace) -> int:
    res = finetune(args)
    if int(os.environ.get("RANK", "0")) == 0:
        print(json.dumps(res))
    return 0


if __name__ == "__main__":  # torchrun -m atlasvla.training.finetune_paper ...
    parser = argparse.ArgumentParser(prog="atlasvla finetune")
    add_arguments(parser)
    raise SystemExit(run(parser.parse_args()))
