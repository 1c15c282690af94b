"""`atlasvla demo`: start the policy service with the bundled checkpoint, run closed-loop episodes
in the simulator through gRPC, print the success rate with its 95% interval and write a video.

    atlasvla demo [--task pick-place] [--episodes 20] [--workers 2] [--video demo.gif] [--checkpoint CKPT]

Episodes run on unseen layout seeds (from --seed on). With --workers N, N processes each run their own
simulator and gRPC client against the one server, which batches their steps; the video is the first
episode of the first worker.
"""

from __future__ import annotations

import argparse
import os
import queue
import signal
import subprocess
import sys
import threading
import time
from typing import IO, Any, Sequence


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The options of `atlasvla demo`."""
    p.add_argument("--task", default="pick-place")
    p.add_argument("--episodes", type=int, default=20, help="enough for a success rate to mean something")
    p.add_argument("--workers", type=int, default=2, help="episodes run in parallel (each its own simulator)")
    p.add_argument("--seed", type=int, default=200000, help="first layout seed (unseen in training)")
    p.add_argument("--checkpoint", default=None, help="default: the bundled checkpoint")
    p.add_argument("--video", default="atlasvla-demo.gif", help="video of the first episode (.gif or .mp4)")
    p.add_argument(
        "--open-loop-steps",
        type=int,
        default=None,
        help="steps between policy queries (default: ServerInfo.execute_steps)",
    )
    p.add_argument("--max-steps", type=int, default=None, help="step limit per episode (default: the task's)")
    p.add_argument("--json", default=None, help="write the results as JSON to this file")
    p.add_argument("--startup-timeout-s", type=float, default=120.0)


def start_server(
    checkpoint: str | None, timeout_s: float, *, serve_args: Sequence[str] = (), stderr: int | IO[Any] | None = None
) -> tuple[subprocess.Popen[str], str]:
    """`atlasvla serve` on 127.0.0.1, port 0, no metrics (then `--checkpoint` if given, then `serve_args`) in a
    subprocess; returns (process, 'host:port') once it is ready.

    A thread reads the server's stdout; its stderr goes to `stderr` (a `subprocess.Popen` value; default: this
    process's). Raises RuntimeError if the server exits first or is not ready within `timeout_s` (then it is killed).
    """
    cmd = [sys.executable, "-m", "atlasvla.cli", "serve", "--host", "127.0.0.1", "--port", "0", "--metrics-port", "-1"]
    if checkpoint:
        cmd += ["--checkpoint", checkpoint]
    cmd += serve_args
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=stderr, text=True)
    lines: queue.Queue[str] = queue.Queue()
    stdout = proc.stdout
    assert stdout is not None  # stdout=PIPE

    def pump() -> None:
        for line in stdout:
            lines.put(line)

    threading.Thread(target=pump, daemon=True).start()
    target: str | None = None
    deadline = time.time() + timeout_s
    while time.time() < deadline:
        try:
            line = lines.get(timeout=0.5)
        except queue.Empty:
            if proc.poll() is not None:
                raise RuntimeError(f"the server exited with code {proc.returncode} before it was ready") from None
            continue
        if "listening on" in line:
            target = line.rsplit(" ", 1)[-1].strip()
        if line.strip().endswith("ready") and target:
            return proc, target
    proc.kill()
    raise RuntimeError(f"the server was not ready within {timeout_s} s")


def stop_server(proc: subprocess.Popen[str], timeout_s: float = 30.0) -> None:
    """SIGTERM (the server drains), then SIGKILL if it has not exited within `timeout_s`."""
    proc.send_signal(signal.SIGTERM)
    try:
        proc.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()


def _demo_worker(
    target: str,
    task: str,
    seeds: list[int],
    open_loop_steps: int,
    max_steps: int | None,
    video: str | None,
    total: int,
) -> list[dict]:
    """One demo process: its own simulator and gRPC client, a share of the `total` seeds."""
    from atlasvla_client import PolicyClient

    from .evaluate import run_episodes

    with PolicyClient(target, image_encoding="png") as client:
        return run_episodes(
            client, task, seeds, open_loop_steps=open_loop_steps, max_steps=max_steps, video=video, total=total
        )


def run(args: argparse.Namespace) -> int:
    """`atlasvla demo`: serve, evaluate through gRPC, print the table, write the video and JSON."""
    from atlasvla_client import PolicyClient
    from atlasvla_client.executor import server_execute_steps

    from .evaluate import print_table, summarize

    workers = max(1, min(args.workers, args.episodes))
    proc, target = start_server(args.checkpoint, args.startup_timeout_s)
    try:
        print(
            f"atlasvla demo: server at {target}; running {args.episodes} {args.task} episode(s), {workers} at a time",
            flush=True,
        )
        with PolicyClient(target) as client:
            info = client.server_info()
        if args.open_loop_steps is None:
            args.open_loop_steps = server_execute_steps(info)
        print(
            f"atlasvla demo: serving preset {info.preset}, checkpoint {info.checkpoint_id}; executing"
            f" {args.open_loop_steps} of every {info.chunk_length} actions",
            flush=True,
        )
        seeds = list(range(args.seed, args.seed + args.episodes))
        shards = [seeds[i::workers] for i in range(workers)]  # interleaved: similar work per worker
        t0 = time.time()
        if workers == 1:
            results = _demo_worker(
                target, args.task, seeds, args.open_loop_steps, args.max_steps, args.video, len(seeds)
            )
        else:
            import multiprocessing as mp
            from concurrent.futures import ProcessPoolExecutor

            with ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn")) as pool:
                futs = [
                    pool.submit(
                        _demo_worker,
                        target,
                        args.task,
                        shard,
                        args.open_loop_steps,
                        args.max_steps,
                        args.video if i == 0 else None,
                        len(seeds),
                    )
                    for i, shard in enumerate(shards)
                ]
                results = [r for f in futs for r in f.result()]
        res = summarize(args.task, results, args.seed, args.open_loop_steps, time.time() - t0)
        res["workers"] = workers
        res["policy"] = f"service {info.checkpoint_id}"
        if args.json:
            import json

            with open(args.json, "w") as f:
                json.dump(res, f, indent=2)
        print_table(res, f"service {info.checkpoint_id}")
        lo, hi = res["ci95"]
        print(
            f"\nsuccess rate: {res['success_rate'] * 100:.0f}% ({res['successes']}/{res['episodes']} unseen layouts, "
            f"95% interval {lo * 100:.0f}-{hi * 100:.0f}%); video: {os.path.abspath(args.video) if args.video else '-'}"
        )
    finally:
        stop_server(proc)
    return 0
