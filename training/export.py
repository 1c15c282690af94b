"""`atlasvla export SRC DST`: a trained checkpoint as shipped, with its inference options (guidance, initial noise,
DDIM steps and spacing, actions executed per chunk) set: float16 weights, or for a sharded paper checkpoint the
served bfloat16 weights, copied shard by shard; never the optimizer state."""

from __future__ import annotations

import argparse
import json

from atlasvla.model.checkpoint import STORAGES, CheckpointError, export_checkpoint, read_config
from atlasvla.model.config import INFERENCE_FIELDS


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("src", help="trained checkpoint folder")
    p.add_argument("dst", help="folder to write the shipped copy into")
    p.add_argument(
        "--storage",
        choices=STORAGES,
        default=None,
        help="weight storage: float16 (every float32 tensor; default for a single-file checkpoint), bfloat16 (the "
        "compute modules', the served dtype of paper; default for a sharded one), float32, as-stored",
    )
    p.add_argument("--float32", action="store_true", help="the same as --storage float32")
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
        storage = "float32" if args.float32 else args.storage
        dst = export_checkpoint(args.src, args.dst, storage=storage, sampling=sampling)
    except CheckpointError as e:
        raise SystemExit(f"atlasvla export: {e}") from e
    cfg, _ = read_config(dst)
    opts = ", ".join(f"{k}={getattr(cfg, k)}" for k in names)
    stored = json.loads((dst / "config.json").read_text()).get("preset", cfg.preset)
    print(f"{dst}: {storage or 'default'} weight storage ({stored}); {opts}")
    return 0
