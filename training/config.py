"""The options of `atlasvla train` and `atlasvla train-expert`: typed, frozen, built from argparse here.

Each command's flags are declared once (`add_train_arguments`, `add_expert_arguments`) with the
dataclass field defaults as their defaults, and `TrainConfig.from_args` / `ExpertTrainConfig.from_args`
turn the parsed namespace into the value the training code reads. Nothing below the command line
sees an `argparse.Namespace`.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass, fields
from typing import TYPE_CHECKING, Any, TypeVar

from atlasvla.model.config import ABLATIONS, AtlasConfig

if TYPE_CHECKING:
    from _typeshed import DataclassInstance


def _positive_int(text: str) -> int:
    v = int(text)
    if v < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {v}")
    return v


def parse_overrides(items: tuple[str, ...], cfg: AtlasConfig) -> dict[str, Any]:
    """`--set FIELD=VALUE` items -> {field: value} typed like `cfg`'s field (booleans: 1/true/yes)."""
    out: dict[str, Any] = {}
    for it in items:
        k, _, v = it.partition("=")
        cur = getattr(cfg, k)
        out[k] = (v.lower() in ("1", "true", "yes")) if isinstance(cur, bool) else type(cur)(v)
    return out


_Config = TypeVar("_Config", bound="DataclassInstance")


def _from_namespace(cls: type[_Config], args: argparse.Namespace, **derived: Any) -> _Config:
    """``cls`` with each field from the attribute of ``args`` of the same name, except the ``derived`` ones."""
    values = {f.name: getattr(args, f.name) for f in fields(cls) if f.name not in derived}
    return cls(**values, **derived)


@dataclass(frozen=True)
class TrainConfig:
    """`atlasvla train`: train a policy on demonstration datasets."""

    data: tuple[str, ...]  # dataset folders
    out: str  # checkpoint folder to write
    preset: str = "tiny"
    steps: int = 400  # optimizer steps
    batch: int = 8  # episodes per step (per process)
    loss_steps: int = 0  # steps of each clip that carry the loss (0 = every step)
    diffusion_repeats: int = 1  # noise draws per observation in the diffusion loss
    max_clip: int = 0  # cap on the clip length (0 = whole episodes)
    lr: float = 5e-4
    weight_decay: float = 0.01
    keypoint_lr_mult: float = 10.0  # LR multiplier of the keypoint stem
    goal_lr_mult: float = 10.0  # LR multiplier of the denoiser's subgoal-condition MLP
    warmup: int = 20  # linear warmup steps of the LR
    clip_grad: float = 1.0  # gradient norm clip
    seed: int = 0
    ablate: tuple[str, ...] = ()  # ablation switches (config.ABLATIONS)
    threads: int = 2  # torch threads per process
    save_every: int = 100  # optimizer steps between checkpoints
    resume: bool = False  # continue from `out` if it holds a train state
    init_from: str = ""  # warm start from this checkpoint folder ("" = from scratch)
    start_step: int = 0  # with init_from: continue the LR schedule of `steps` from this step, after a new warmup
    stop_after_minutes: float = 0.0  # end at the last save point that fits in this many minutes (0 = at `steps`)
    stats_from_data: bool = False  # a warm start's action normalisation from the data, not from its checkpoint
    max_episodes: int = 0  # at most this many episodes per dataset (0 = all)
    probe_episodes: int = 16  # episodes of the conditioning probe at each save (0 = off)
    progress: bool = True  # a tqdm bar
    overrides: tuple[str, ...] = ()  # `--set FIELD=VALUE` config overrides

    @classmethod
    def from_args(cls, args: argparse.Namespace) -> "TrainConfig":
        return _from_namespace(
            cls,
            args,
            data=tuple(args.data),
            out=str(args.out),
            ablate=tuple(args.ablate),
            progress=not args.no_progress,
            overrides=tuple(args.set),
        )


@dataclass(frozen=True)
class ExpertTrainConfig:
    """`atlasvla train-expert`: fit the action expert on conditions cached from a frozen checkpoint."""

    init_from: str  # checkpoint whose encoder is frozen and whose denoiser is fine-tuned
    data: tuple[str, ...]  # dataset folders
    out: str  # checkpoint folder to write
    steps: int = 3000  # optimizer steps
    batch: int = 256  # cached steps per optimizer step
    lr: float = 3e-4
    weight_decay: float = 0.01
    warmup: int = 50  # linear warmup steps of the LR
    clip_grad: float = 1.0  # gradient norm clip
    seed: int = 0
    threads: int = 2  # torch threads
    cache_batch: int = 16  # episodes rolled through the encoder at once
    max_episodes: int = 0  # at most this many episodes per dataset (0 = all)
    train_subgoal: bool = True  # the subgoal head trains on its own loss (False: frozen too)
    subgoal_final: bool = False  # set config.subgoal_final in the new checkpoint
    cfg_joint_dropout: float | None = None  # set config.cfg_joint_dropout in the new checkpoint (None: the parent's)
    save_every: int = 500  # optimizer steps between checkpoints
    resume: bool = False  # continue from `out` if it holds a train state
    progress: bool = True  # a tqdm bar and progress lines on stderr

    @classmethod
    def from_args(cls, args: argparse.Namespace) -> "ExpertTrainConfig":
        return _from_namespace(
            cls,
            args,
            init_from=str(args.init_from),
            data=tuple(args.data),
            out=str(args.out),
            train_subgoal=not args.no_subgoal,
            progress=not args.no_progress,
        )


def add_train_arguments(p: argparse.ArgumentParser) -> None:
    """The flags of `atlasvla train` (defaults: TrainConfig's)."""
    d = TrainConfig
    p.add_argument("--data", action="append", required=True, help="dataset folder (repeatable)")
    p.add_argument("--preset", default=d.preset)
    p.add_argument("--out", required=True, help="checkpoint folder to write")
    p.add_argument("--steps", type=int, default=d.steps, help="optimizer steps")
    p.add_argument("--batch", type=int, default=d.batch, help="episodes per step (per process)")
    p.add_argument(
        "--loss-steps", type=int, default=d.loss_steps, help="steps of each clip that carry the loss (0 = every step)"
    )
    p.add_argument(
        "--diffusion-repeats",
        type=_positive_int,
        default=d.diffusion_repeats,
        help="noise draws per observation in the diffusion loss (observe runs once)",
    )
    p.add_argument("--max-clip", type=int, default=d.max_clip, help="cap clip length (0 = whole episodes)")
    p.add_argument("--lr", type=float, default=d.lr)
    p.add_argument("--weight-decay", type=float, default=d.weight_decay)
    p.add_argument(
        "--keypoint-lr-mult",
        type=float,
        default=d.keypoint_lr_mult,
        help="LR multiplier of the keypoint stem (config.keypoints > 0)",
    )
    p.add_argument(
        "--goal-lr-mult",
        type=float,
        default=d.goal_lr_mult,
        help="LR multiplier of the denoiser's subgoal-condition MLP (config.subgoal_cond)",
    )
    p.add_argument("--warmup", type=int, default=d.warmup)
    p.add_argument("--clip-grad", type=float, default=d.clip_grad)
    p.add_argument("--seed", type=int, default=d.seed)
    p.add_argument("--ablate", action="append", default=[], choices=list(ABLATIONS))
    p.add_argument("--threads", type=int, default=d.threads, help="torch threads per process")
    p.add_argument(
        "--save-every", type=int, default=d.save_every, help="optimizer steps between checkpoints (0: only at the end)"
    )
    p.add_argument("--resume", action="store_true", help="continue from --out if it holds a train state")
    p.add_argument(
        "--init-from",
        default=d.init_from,
        metavar="CKPT",
        help="warm start from a checkpoint folder: its config (plus --set / --ablate) and action "
        "normalisation, its weights; modules it lacks start fresh (new optimizer and schedule)",
    )
    p.add_argument(
        "--start-step",
        type=int,
        default=d.start_step,
        metavar="N",
        help="with --init-from: go on with a run whose train state is lost from its weights at step N (e.g. "
        "committed ones): the LR schedule of --steps from step N, reached by a new --warmup (a fresh optimizer)",
    )
    p.add_argument(
        "--stop-after-minutes",
        type=float,
        default=d.stop_after_minutes,
        metavar="M",
        help="end at the last save point that fits in M minutes of this run (0: train to --steps); --resume goes on",
    )
    p.add_argument(
        "--stats-from-data",
        action="store_true",
        help="with --init-from: normalise actions by the data's q01 / q99, not the checkpoint's (a warm start on "
        "another task or robot, e.g. LIBERO from the pick-place checkpoint, whose actions the old range would clip)",
    )
    p.add_argument(
        "--max-episodes", type=int, default=d.max_episodes, help="use at most N episodes per dataset (0 = all)"
    )
    p.add_argument(
        "--probe-episodes",
        type=int,
        default=d.probe_episodes,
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


def add_expert_arguments(p: argparse.ArgumentParser) -> None:
    """The flags of `atlasvla train-expert` (defaults: ExpertTrainConfig's)."""
    d = ExpertTrainConfig
    p.add_argument(
        "--init-from",
        required=True,
        metavar="CKPT",
        help="checkpoint folder whose encoder is frozen and whose denoiser is fine-tuned",
    )
    p.add_argument("--data", action="append", required=True, help="dataset folder (repeatable)")
    p.add_argument("--out", required=True, help="checkpoint folder to write")
    p.add_argument("--steps", type=int, default=d.steps, help="optimizer steps")
    p.add_argument("--batch", type=int, default=d.batch, help="cached steps per optimizer step")
    p.add_argument("--lr", type=float, default=d.lr)
    p.add_argument("--weight-decay", type=float, default=d.weight_decay)
    p.add_argument("--warmup", type=int, default=d.warmup)
    p.add_argument("--clip-grad", type=float, default=d.clip_grad)
    p.add_argument("--seed", type=int, default=d.seed)
    p.add_argument("--threads", type=int, default=d.threads, help="torch threads")
    p.add_argument("--cache-batch", type=int, default=d.cache_batch, help="episodes rolled through the encoder at once")
    p.add_argument(
        "--max-episodes", type=int, default=d.max_episodes, help="use at most N episodes per dataset (0 = all)"
    )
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
    p.add_argument(
        "--cfg-joint-dropout",
        type=float,
        default=d.cfg_joint_dropout,
        metavar="P",
        help="drop both conditions together with probability P, training guidance's unconditional branch "
        "(config cfg_joint_dropout, recorded in the new checkpoint's config; default: the parent's)",
    )
    p.add_argument(
        "--save-every", type=int, default=d.save_every, help="optimizer steps between checkpoints (0: only at the end)"
    )
    p.add_argument("--resume", action="store_true", help="continue from --out if it holds a train state")
    p.add_argument("--no-progress", action="store_true")
