"""`atlasvla eval`: closed-loop evaluation in the pybullet simulator.

    atlasvla eval --task pick-place --episodes 50 --seed 100000 --checkpoint CKPT [--ablate world] [--json F]
    atlasvla eval --task pick-place --episodes 50 --target localhost:50051          (through the gRPC service)

Episode i uses layout seed S + i; the default S = 100000 keeps evaluation layouts apart from the
collected training layouts (seeds 0 .. N-1 and their retries). Success is judged by the simulator.
Prints a table and optionally writes JSON: success rate with a 95% Wilson interval, steps to success,
and step latency percentiles (inference steps, client side).
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path
from typing import Any

import numpy as np

from atlasvla.model.config import ABLATIONS
from atlasvla.model.scheduler import SPACINGS
from atlasvla_client.latency import latency_summary
from atlasvla_client.protocol import EpisodeClient


def wilson_interval(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """Wilson score interval of a success rate ``k / n`` (``z = 1.96``: 95 %)."""
    if n == 0:
        return (0.0, 1.0)
    p = k / n
    d = 1 + z * z / n
    c = (p + z * z / (2 * n)) / d
    h = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / d
    return (max(0.0, c - h), min(1.0, c + h))


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--task", required=True, help="pick-place | pick-place-order | return-to-start")
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument("--seed", type=int, default=100000, help="first layout seed (episode i uses seed + i)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--target", help="host:port of a running PolicyService")
    g.add_argument("--checkpoint", help="checkpoint folder, evaluated in-process (default: the bundled one)")
    p.add_argument(
        "--ablate",
        action="append",
        default=[],
        choices=list(ABLATIONS),
        help="inference-time ablation switch (with --checkpoint)",
    )
    p.add_argument(
        "--ddim-spacing",
        default=None,
        choices=list(SPACINGS),
        help="DDIM timestep spacing to sample with (with --checkpoint; default: the checkpoint's config)",
    )
    p.add_argument(
        "--cfg-scale",
        type=float,
        default=None,
        help="classifier-free guidance scale s to sample with, eps_u + s (eps_c - eps_u); 1 = the conditional "
        "branch alone, half the denoiser's work (with --checkpoint; default: the checkpoint's config)",
    )
    p.add_argument(
        "--noise-scale",
        type=float,
        default=None,
        help="standard deviation of the initial DDIM noise, a sampling temperature; 1 = N(0, I) "
        "(with --checkpoint; default: the checkpoint's config)",
    )
    p.add_argument("--token", default=None, help="bearer token for --target")
    p.add_argument(
        "--open-loop-steps",
        type=int,
        default=None,
        help="steps between policy queries (default: the checkpoint's execute_steps, ServerInfo.execute_steps)",
    )
    p.add_argument(
        "--executor",
        default="open_loop",
        choices=["open_loop", "blend"],
        help="open_loop: run each chunk's first --open-loop-steps actions; blend: temporal ensembling "
        "of every chunk still covering the step (atlasvla_client.executor)",
    )
    p.add_argument(
        "--blend-prefer",
        default="newer",
        choices=["older", "newer"],
        help="with --executor blend: which predictions weigh more (exp weights on their age)",
    )
    p.add_argument("--image-size", type=int, default=128, help="simulator wrist frame size, pixels")
    p.add_argument("--max-steps", type=int, default=None)
    p.add_argument("--video", default=None, help="write the first episode's video here (.gif/.mp4)")
    p.add_argument("--json", default=None, help="write the results as JSON to this file")
    p.add_argument("--threads", type=int, default=1, help="torch threads (in-process, per worker)")
    p.add_argument(
        "--workers",
        type=int,
        default=1,
        help="evaluation processes, each with its own simulator and policy (seeds interleaved)",
    )


def run_episodes(
    client: EpisodeClient,
    task: str,
    seeds: list[int],
    *,
    open_loop_steps: int = 8,
    image_size: int = 128,
    max_steps: int | None = None,
    video: str | None = None,
    progress: bool = True,
    total: int | None = None,
    executor: str = "open_loop",
    blend_prefer: str = "newer",
) -> list[dict]:
    """Closed-loop episodes of `task` on layout `seeds` in one simulator through `client`, one result dict
    each (seed, success, steps, latency_ms of the chunk steps, failed_early, task_state); `video` records the
    first. `total`: the episodes of the whole run, for the progress lines (default len(seeds))."""
    total = len(seeds) if total is None else total
    from atlasvla_client.envs.pybullet.bridge import run_episode
    from atlasvla_client.envs.pybullet.env import PandaTabletopEnv
    from atlasvla_client.executor import ActionChunkExecutor

    results: list[dict[str, Any]] = []
    with PandaTabletopEnv(image_size=image_size, on_slow_render="warn") as env:
        for i, seed in enumerate(seeds):
            ex = ActionChunkExecutor(mode=executor, open_loop_steps=open_loop_steps, blend_prefer=blend_prefer)
            rec = video is not None and i == 0
            r = run_episode(
                client, env, task, seed, ex, max_steps=max_steps, record=rec, video_path=video if rec else None
            )
            lat = [r.latencies[t] for t in r.inference_steps]  # the steps that sampled a chunk
            results.append(
                {
                    "seed": seed,
                    "success": bool(r.success),
                    "steps": int(r.steps),
                    "latency_ms": lat,
                    "failed_early": bool(r.failed_early),
                    "task_state": r.task_state,
                }
            )
            if progress:
                k = sum(x["success"] for x in results)
                where = f"episode {i + 1}/{total}" if len(seeds) == total else f"worker episode {i + 1}/{len(seeds)}"
                print(
                    f"  {where} seed {seed}: {'success' if r.success else 'fail'} in {r.steps} steps   ({k}/{i + 1})",
                    flush=True,
                )
    return results


def summarize(
    task: str,
    results: list[dict],
    first_seed: int,
    open_loop_steps: int,
    wall_s: float,
    executor: str = "open_loop",
    blend_prefer: str = "newer",
) -> dict:
    """Success rate with a 95% Wilson interval, steps to success and latency percentiles."""
    results = sorted(results, key=lambda x: x["seed"])
    episodes = len(results)
    k = sum(x["success"] for x in results)
    lo, hi = wilson_interval(k, episodes)
    steps_ok = [x["steps"] for x in results if x["success"]]
    lat = latency_summary((v for x in results for v in x["latency_ms"]), empty=float("nan"))
    return {
        "task": task,
        "episodes": episodes,
        "first_seed": first_seed,
        "successes": k,
        "success_rate": k / max(1, episodes),
        "ci95": [lo, hi],
        "steps_to_success_mean": float(np.mean(steps_ok)) if steps_ok else None,
        "steps_to_success_median": float(np.median(steps_ok)) if steps_ok else None,
        "latency_ms": {"p50": lat["p50_ms"], "p90": lat["p90_ms"], "p99": lat["p99_ms"]},
        "open_loop_steps": open_loop_steps,
        "executor": executor if executor == "open_loop" else f"{executor}-{blend_prefer}",
        "wall_s": round(wall_s, 1),
        "per_episode": results,
    }


def evaluate(
    client: EpisodeClient,
    task: str,
    episodes: int,
    seed: int,
    *,
    open_loop_steps: int = 8,
    image_size: int = 128,
    max_steps: int | None = None,
    video: str | None = None,
    progress: bool = True,
    executor: str = "open_loop",
    blend_prefer: str = "newer",
) -> dict:
    """``episodes`` closed-loop episodes of ``task`` on layout seeds ``seed, seed + 1, ...``, summarized."""
    t0 = time.time()
    results = run_episodes(
        client,
        task,
        list(range(seed, seed + episodes)),
        open_loop_steps=open_loop_steps,
        image_size=image_size,
        max_steps=max_steps,
        video=video,
        progress=progress,
        total=episodes,
        executor=executor,
        blend_prefer=blend_prefer,
    )
    return summarize(task, results, seed, open_loop_steps, time.time() - t0, executor, blend_prefer)


def print_table(res: dict, label: str) -> None:
    """One table row: success, its 95 % interval, mean steps to success and latency p50 / p99."""
    lo, hi = res["ci95"]
    print(f"\n{'policy':28s} {'task':18s} {'success':>9s} {'95% CI':>15s} {'steps':>7s} {'p50 ms':>8s} {'p99 ms':>8s}")
    st = res["steps_to_success_mean"]
    print(
        f"{label[:28]:28s} {res['task']:18s} {res['successes']:>4d}/{res['episodes']:<4d} "
        f"[{lo * 100:5.1f}, {hi * 100:5.1f}]% {(f'{st:.1f}' if st else '-'):>7s} "
        f"{res['latency_ms']['p50']:8.1f} {res['latency_ms']['p99']:8.1f}"
    )


def _make_client(args: argparse.Namespace) -> tuple[EpisodeClient, str]:
    if args.target:
        from atlasvla_client import PolicyClient

        return PolicyClient(args.target, token=args.token, image_encoding="png"), f"service {args.target}"
    import torch

    from atlasvla.model.policy import DEFAULT_CHECKPOINT, AtlasPolicy

    from .local_client import LocalPolicyClient

    torch.set_num_threads(max(1, args.threads))
    ck = args.checkpoint or str(DEFAULT_CHECKPOINT)
    policy = AtlasPolicy.from_checkpoint(ck, ablations=args.ablate, overrides=_sampling_overrides(args) or None)
    return LocalPolicyClient(policy), _label(args, Path(ck).name)


def _sampling_overrides(args: argparse.Namespace) -> dict:
    """The inference options chosen on the command line (`--ddim-spacing`, `--cfg-scale`, `--noise-scale`) as
    config fields."""
    out = {}
    if getattr(args, "ddim_spacing", None):
        out["ddim_spacing"] = args.ddim_spacing
    if getattr(args, "cfg_scale", None) is not None:
        out["cfg_scale"] = float(args.cfg_scale)
    if getattr(args, "noise_scale", None) is not None:
        out["noise_scale"] = float(args.noise_scale)
    return out


def _label(args: argparse.Namespace, name: str) -> str:
    """The policy's name in the table: `name` (its checkpoint folder), ablations, chosen sampling options."""
    o = _sampling_overrides(args)
    return (
        name
        + (f" -{'-'.join(args.ablate)}" if args.ablate else "")
        + (f" ddim={o['ddim_spacing']}" if "ddim_spacing" in o else "")
        + (f" cfg={o['cfg_scale']:g}" if "cfg_scale" in o else "")
        + (f" noise={o['noise_scale']:g}" if "noise_scale" in o else "")
    )


def _worker(args: argparse.Namespace, seeds: list[int]) -> list[dict]:
    """One evaluation process: its own simulator and (in-process) policy, a share of the seeds."""
    client, _ = _make_client(args)
    return run_episodes(
        client,
        args.task,
        seeds,
        open_loop_steps=args.open_loop_steps,
        image_size=args.image_size,
        max_steps=args.max_steps,
        video=None,
        progress=True,
        total=args.episodes,
        executor=args.executor,
        blend_prefer=args.blend_prefer,
    )


def execute_steps_of(checkpoint: str | None = None, target: str | None = None, token: str | None = None) -> int:
    """The actions per chunk the policy is evaluated with: ``ServerInfo.execute_steps`` of the service at
    ``target``, else the ``execute_steps`` of the checkpoint folder's config (default: the bundled one; 0 there
    means the whole chunk)."""
    if target:
        from atlasvla_client import PolicyClient
        from atlasvla_client.executor import server_execute_steps

        with PolicyClient(target, token=token) as client:
            return server_execute_steps(client.server_info())
    from atlasvla.model.checkpoint import read_config
    from atlasvla.model.policy import DEFAULT_CHECKPOINT

    cfg, _ = read_config(checkpoint or DEFAULT_CHECKPOINT)
    return cfg.executed_per_chunk


def run(args: argparse.Namespace) -> int:
    """`atlasvla eval`: run, print the table, write the JSON."""
    if args.target and _sampling_overrides(args):
        raise SystemExit(
            "--ddim-spacing, --cfg-scale and --noise-scale need --checkpoint (the service samples with its own config)"
        )
    if args.open_loop_steps is None:
        args.open_loop_steps = execute_steps_of(args.checkpoint, args.target, args.token)
    workers = max(1, min(args.workers, args.episodes))
    if workers == 1:
        client, label = _make_client(args)
        res = evaluate(
            client,
            args.task,
            args.episodes,
            args.seed,
            open_loop_steps=args.open_loop_steps,
            image_size=args.image_size,
            max_steps=args.max_steps,
            video=args.video,
            executor=args.executor,
            blend_prefer=args.blend_prefer,
        )
    else:
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor

        label = f"service {args.target}" if args.target else _label(args, Path(args.checkpoint or "bundled").name)
        seeds = list(range(args.seed, args.seed + args.episodes))
        shards = [seeds[i::workers] for i in range(workers)]  # interleaved: similar work per worker
        t0 = time.time()
        with ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn")) as pool:
            futs = [pool.submit(_worker, args, sh) for sh in shards]
            results = [r for f in futs for r in f.result()]
        if args.video:
            print("note: --video is written only with --workers 1", flush=True)
        res = summarize(
            args.task, results, args.seed, args.open_loop_steps, time.time() - t0, args.executor, args.blend_prefer
        )
        res["workers"] = workers
    res["policy"] = label
    for k in ("ddim_spacing", "cfg_scale", "noise_scale"):  # None: the checkpoint's own
        res[k] = _sampling_overrides(args).get(k)
    print_table(res, label)
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(res, indent=2))
    return 0
