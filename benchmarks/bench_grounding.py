"""Grounding benchmark: how many optimizer steps until a from-scratch `tiny` model's conditioning
reads WHERE the object is from the first frame, with and without the auxiliary subgoal loss.

Trains on the anchored first frames of N demonstrations of a dataset (one step per iteration, all N
layouts in the batch), and every --every iterations runs the trainer's conditioning probe on those
layouts: the spread of the first predicted chunk across layouts vs the demonstrations' and their
correlation, and (with the subgoal head) the grasp subgoal's error vs a constant guess.

    python benchmarks/bench_grounding.py --data data/pick-place [--iters 101] [--layouts 16]
        [--weights 0 1] [--threads 1] [--json FILE]

Prints one JSON object and a table (rows: weight x iteration).
"""
from __future__ import annotations

import argparse
import json
import os
import time

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import numpy as np  # noqa: E402
import torch  # noqa: E402

from atlasvla.model.config import get_preset  # noqa: E402
from atlasvla.model.network import AtlasVLA  # noqa: E402
from atlasvla.model.normalize import ActionStats  # noqa: E402
from atlasvla.model.train import load_dataset  # noqa: E402
from atlasvla.model.training import clip_loss, collate_clips, conditioning_probe, prepare_episode  # noqa: E402


def run(data: str, weight: float, iters: int, layouts: int, every: int, lr: float, seed: int) -> list[dict]:
    eps = load_dataset([data], layouts)
    cfg = get_preset("tiny", subgoal_loss_weight=float(weight))
    stats = ActionStats.from_actions(np.concatenate([e.actions for e in eps]))
    prep = [prepare_episode(e, cfg, stats) for e in eps]
    torch.manual_seed(seed)
    model = AtlasVLA(cfg).train()
    opt = torch.optim.AdamW(model.parameters(), lr=lr)
    clip = collate_clips(prep, 1, cfg)                       # the anchored first frame of each layout
    g = torch.Generator().manual_seed(seed)
    rows, t0 = [], time.perf_counter()
    for it in range(iters):
        opt.zero_grad()
        loss, parts, _ = clip_loss(model, clip, generator=g, backward=True, repeats=4)
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()
        if it % every == 0 or it == iters - 1:
            probe = conditioning_probe(model, prep, stats)
            rows.append({"subgoal_loss_weight": weight, "iter": it, "diffusion_loss": round(parts["diffusion"], 4),
                         "wall_s": round(time.perf_counter() - t0, 1),
                         **{k: round(v, 4) for k, v in probe.items()}})
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", required=True, help="dataset folder (atlasvla collect)")
    ap.add_argument("--iters", type=int, default=101)
    ap.add_argument("--layouts", type=int, default=16)
    ap.add_argument("--every", type=int, default=25)
    ap.add_argument("--weights", type=float, nargs="+", default=[0.0, 1.0])
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--json", default="")
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    rows = []
    for w in a.weights:
        rows += run(a.data, w, a.iters, a.layouts, a.every, a.lr, a.seed)
    out = {"benchmark": "grounding", "data": a.data, "layouts": a.layouts, "threads": a.threads, "rows": rows}
    print(json.dumps(out))
    cols = ["subgoal_loss_weight", "iter", "pred_std_x", "demo_std_x", "corr_x", "pred_std_y", "corr_y",
            "subgoal_err_m", "subgoal_spread_m", "wall_s"]
    print(" | ".join(f"{c:>12}" for c in cols))
    for r in rows:
        print(" | ".join(f"{r.get(c, float('nan')):>12}" for c in cols))
    if a.json:
        with open(a.json, "w") as f:
            json.dump(out, f, indent=2)


if __name__ == "__main__":
    main()
