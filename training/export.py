"""`atlasvla export SRC DST`: a trained checkpoint as shipped (float16 weights, no optimizer state), with
its inference options (guidance, initial noise, DDIM steps and spacing, actions executed per chunk) set."""

from __future__ import annotations

import argparse

from atlasvla.model.checkpoint import CheckpointError, export_checkpoint, read_config
from atlasvla.model.config import INFERENCE_FIELDS


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("src", help="trained checkpoint folder")
    p.add_argument("dst", help="folder to write the shipped copy into")
    p.add_argument("--float32", action="store_true", help="keep float32 weight storage (default: float16)")
    p.add_argument("--cfg-scale", type=float, default=None, help="classifier-free guidance scale to sample with")
    p.add_argument("--noise-scale", type=float, default=None, help="std of the initial DDIM noise (1 = N(0, I))")
    p.add_argument("--ddim-steps", type=int, default=None, help="DDIM steps per chunk")
    p.add_argument("--ddim-spacing", default=None, help="DDIM timestep spacing: leading | trailing | linspace")
    p.add_argument("--execute-steps", type=int, default=None, help="actions a client executes per chunk (0 = all)")


def run(args: argparse.Namespace) -> int:
    """`atlasvla export SRC DST`: the shipped copy of a checkpoint, with the sampling options given."""
    names = sorted(INFERENCE_FIELDS)  # each has its flag above
    sampling = {k: getattr(args, k) for k in names if getattr(args, k) is not None}
    try:
        dst = export_checkpoint(args.src, args.dst, half=not args.float32, sampling=sampling)
    except CheckpointError as e:
        raise SystemExit(f"atlasvla export: {e}") from e
    cfg, _ = read_config(dst)
    opts = ", ".join(f"{k}={getattr(cfg, k)}" for k in names)
    print(f"{dst}: {'float32' if args.float32 else 'float16'} weights; {opts}")
    return 0
