"""`atlasvla demo`: start the policy service with the bundled checkpoint, run closed-loop episodes
in the simulator through gRPC, print the success rate and write a video.

    atlasvla demo [--task pick-place] [--episodes 3] [--video demo.gif] [--checkpoint CKPT]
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
    p.add_argument("--episodes", type=int, default=3)
    p.add_argument("--seed", type=int, default=200000, help="first layout seed (unseen in training)")
    p.add_argument("--checkpoint", default=None, help="default: the bundled checkpoint")
    p.add_argument("--video", default="atlasvla-demo.gif", help="video of the first episode (.gif or .mp4)")
    p.add_argument("--open-loop-steps", type=int, default=8)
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


def run(args: argparse.Namespace) -> int:
    """`atlasvla demo`: serve, evaluate through gRPC, print the table, write the video and JSON."""
    from atlasvla_client import PolicyClient

    from .evaluate import evaluate, print_table

    proc, target = start_server(args.checkpoint, args.startup_timeout_s)
    try:
        print(f"atlasvla demo: server at {target}; running {args.episodes} {args.task} episode(s)", flush=True)
        with PolicyClient(target, image_encoding="png") as client:
            info = client.server_info()
            print(f"atlasvla demo: serving preset {info.preset}, checkpoint {info.checkpoint_id}", flush=True)
            res = evaluate(
                client,
                args.task,
                args.episodes,
                args.seed,
                open_loop_steps=args.open_loop_steps,
                max_steps=args.max_steps,
                video=args.video,
            )
        res["policy"] = f"service {info.checkpoint_id}"
        if args.json:
            import json

            with open(args.json, "w") as f:
                json.dump(res, f, indent=2)
        print_table(res, f"service {info.checkpoint_id}")
        print(
            f"\nsuccess rate: {res['success_rate'] * 100:.0f}% ({res['successes']}/{res['episodes']}); "
            f"video: {os.path.abspath(args.video) if args.video else '-'}"
        )
    finally:
        stop_server(proc)
    return 0
