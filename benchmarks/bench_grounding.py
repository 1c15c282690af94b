"""Grounding benchmark: how fast does a from-scratch `tiny` model's conditioning learn WHERE the object
is, read from the first frame of layouts it was NOT trained on? Three variants of the same model:

  base      keypoints=0, subgoal_loss_weight=0   (the paper's losses and encoder, from scratch)
  subgoal   keypoints=0, subgoal_loss_weight=1   (+ the auxiliary next-subgoal loss)
  keypoints keypoints=8, subgoal_loss_weight=1   (+ the 3D keypoint stem: the `tiny` preset)
(all three with subgoal_cond off: it changes only the denoiser, which this benchmark does not read)

Each trains on the anchored first frames of --train layouts (--batch random ones per step, the full
loss of `clip_loss`), and every --every steps reads the grasp subgoal from the conditions of --held
other layouts. For `base`, which has no subgoal head, a linear probe (least squares, fitted on the
training layouts' flattened conditions) reads it instead. Prints one JSON object and a table.

    python benchmarks/bench_grounding.py --data data/pick-place [--iters 76] [--threads 1] [--json FILE]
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
from atlasvla.training.clips import clip_loss, collate_clips, param_groups, prepare_episode  # noqa: E402
from atlasvla.training.loop import load_dataset  # noqa: E402

VARIANTS = {
    "base": dict(keypoints=0, subgoal_loss_weight=0.0, subgoal_cond=False),
    "subgoal": dict(keypoints=0, subgoal_loss_weight=1.0, subgoal_cond=False),
    "keypoints": dict(keypoints=8, subgoal_loss_weight=1.0, subgoal_cond=False),
}


@torch.no_grad()
def _conditions(model, clip):
    cond, _, _ = model.observe(model.empty_memory(clip.active.shape[0]), clip.step_batch(0, torch.device("cpu"), 0))
    return cond


@torch.no_grad()
def _read_subgoal(model, train_clip, held_clip) -> np.ndarray:
    model.eval()
    try:
        held = _conditions(model, held_clip)
        if model.subgoal_head is not None:
            return model.predict_subgoal(held).numpy()
        tr = _conditions(model, train_clip)  # linear probe on the conditions

        def feat(c):
            return np.c_[torch.cat([c.ego.flatten(1), c.world.flatten(1)], -1).numpy(), np.ones(c.ego.shape[0])]

        w, *_ = np.linalg.lstsq(feat(tr), train_clip.subgoal[:, 0, :3].numpy(), rcond=1e-3)
        return feat(held) @ w
    finally:
        model.train()


def run(
    variant: str, data: str, iters: int, n_train: int, n_held: int, batch: int, every: int, lr: float, seed: int
) -> list[dict]:
    eps = load_dataset([data], n_train + n_held)
    cfg = get_preset("tiny", **VARIANTS[variant])
    stats = ActionStats.from_actions(np.concatenate([e.actions for e in eps]))
    prep = [prepare_episode(e, cfg, stats) for e in eps]
    train, held = prep[:n_train], prep[n_train:]
    train_clip, held_clip = collate_clips(train, 1, cfg), collate_clips(held, 1, cfg)
    truth = held_clip.subgoal[:, 0, :3].numpy() * cfg.subgoal_scale_m
    torch.manual_seed(seed)
    model = AtlasVLA(cfg).train()
    opt = torch.optim.AdamW(
        [{k: v for k, v in g.items() if k != "lr_mult"} | {"lr": lr * g["lr_mult"]} for g in param_groups(model, 10.0)],
        lr=lr,
    )  # as `atlasvla train`
    g, rng = torch.Generator().manual_seed(seed), np.random.default_rng(seed)
    rows, t0 = [], time.perf_counter()
    for it in range(iters):
        clip = collate_clips([train[i] for i in rng.choice(n_train, batch, replace=False)], 1, cfg)
        opt.zero_grad()
        clip_loss(model, clip, generator=g, backward=True, repeats=4)
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()
        if it % every == 0 or it == iters - 1:
            pred = _read_subgoal(model, train_clip, held_clip) * cfg.subgoal_scale_m
            row = {"variant": variant, "iter": it, "wall_s": round(time.perf_counter() - t0, 1)}
            for i, ax in enumerate("xy"):
                row[f"err_{ax}_m"] = round(float(np.abs(pred[:, i] - truth[:, i]).mean()), 4)
                row[f"const_{ax}_m"] = round(float(np.abs(truth[:, i] - truth[:, i].mean()).mean()), 4)
                row[f"corr_{ax}"] = round(float(np.corrcoef(pred[:, i], truth[:, i])[0, 1]), 3)
            rows.append(row)
            print(json.dumps(row), flush=True)
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", required=True, help="dataset folder (atlasvla collect)")
    ap.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    ap.add_argument("--iters", type=int, default=76)
    ap.add_argument("--train", type=int, default=80)
    ap.add_argument("--held", type=int, default=16)
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--every", type=int, default=25)
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--json", default="")
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    rows = [r for v in a.variants for r in run(v, a.data, a.iters, a.train, a.held, a.batch, a.every, a.lr, a.seed)]
    out = {
        "benchmark": "grounding",
        "data": a.data,
        "train_layouts": a.train,
        "held_out_layouts": a.held,
        "batch": a.batch,
        "threads": a.threads,
        "rows": rows,
    }
    print(json.dumps(out))
    cols = ["variant", "iter", "err_x_m", "const_x_m", "corr_x", "err_y_m", "const_y_m", "corr_y", "wall_s"]
    print(" | ".join(f"{c:>10}" for c in cols))
    for r in rows:
        print(" | ".join(f"{r[c]:>10}" for c in cols))
    if a.json:
        with open(a.json, "w") as f:
            json.dump(out, f, indent=2)


if __name__ == "__main__":
    main()
