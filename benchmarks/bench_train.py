"""Seconds per `atlasvla train` step for ways of spending the same cores: P processes (torchrun, DDP) x T threads.

    python benchmarks/bench_train.py --data data/pick-place                       # 1x2 against 2x1, 3 rounds
    python benchmarks/bench_train.py --data D --layouts 1x2 2x1 1x1 --steps 4 --rounds 2 --json out.json

Every layout trains the same run from scratch (`--preset tiny`, 8 episodes a step in all: each of P processes draws
8 / P, `--batch`; `--threads T` each) for `--steps` steps into a temporary folder, and the time per step is the
trainer's own (its "saved" progress line: the optimizer steps after loading the data, the first included).
Layouts are interleaved round by round, so a change in the machine's load shows in every layout alike; the
table gives each layout's median and its speed relative to the first layout. Prints the table and the JSON
document (also written to ``--json``).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from typing import Any, Dict, List, Tuple

from _common import emit_json  # noqa: E402  (benchmarks/ is on sys.path when run as a script)

EPISODES_PER_STEP = 8


def parse_layout(text: str) -> Tuple[int, int]:
    """'PxT' -> (processes, threads per process); P must divide the 8 episodes of a step."""
    try:
        p, t = (int(x) for x in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"layout {text!r} is not PxT, e.g. 2x1") from None
    if p < 1 or t < 1 or EPISODES_PER_STEP % p:
        raise argparse.ArgumentTypeError(f"layout {text!r}: need P >= 1 dividing {EPISODES_PER_STEP} and T >= 1")
    return p, t


def train_command(args: argparse.Namespace, procs: int, threads: int, out: str) -> List[str]:
    torchrun = os.path.join(os.path.dirname(sys.executable), "torchrun")
    cmd = [torchrun, "--standalone", "--nproc-per-node", str(procs), "-m", "atlasvla.training.train"]
    for d in args.data:
        cmd += ["--data", d]
    cmd += ["--preset", "tiny", "--out", out, "--steps", str(args.steps), "--batch", str(EPISODES_PER_STEP // procs)]
    cmd += ["--threads", str(threads), "--save-every", "0", "--seed", "0", "--no-progress"]
    if args.max_episodes:
        cmd += ["--max-episodes", str(args.max_episodes)]
    if args.max_clip:
        cmd += ["--max-clip", str(args.max_clip)]
    return cmd


def seconds_per_step(stdout: str) -> float:
    """The s_per_step of the trainer's last "saved" progress line."""
    found = None
    for line in stdout.splitlines():
        line = line.strip()
        if line.startswith("{") and '"saved"' in line:
            found = json.loads(line)
    if found is None:
        raise RuntimeError("the trainer printed no 'saved' progress line")
    return float(found["s_per_step"])


def run_layout(args: argparse.Namespace, procs: int, threads: int) -> float:
    out = tempfile.mkdtemp(prefix="bench_train_")
    try:
        env = dict(os.environ, OMP_NUM_THREADS=str(threads))
        proc = subprocess.run(
            train_command(args, procs, threads, out), capture_output=True, text=True, env=env, timeout=args.timeout_s
        )
        if proc.returncode != 0:
            raise RuntimeError(f"{procs}x{threads} failed (rc {proc.returncode}):\n{proc.stderr[-3000:]}")
        return seconds_per_step(proc.stdout)
    finally:
        shutil.rmtree(out, ignore_errors=True)


def main(argv: List[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", action="append", required=True, help="dataset folder (repeatable)")
    ap.add_argument("--layouts", type=parse_layout, nargs="+", default=[(1, 2), (2, 1)], help="PxT each")
    ap.add_argument("--steps", type=int, default=3, help="optimizer steps per measurement")
    ap.add_argument("--rounds", type=int, default=3, help="measurements of every layout, interleaved")
    ap.add_argument("--max-episodes", type=int, default=16, help="episodes loaded (0 = all)")
    ap.add_argument("--max-clip", type=int, default=0, help="cap on the clip length (0 = whole episodes)")
    ap.add_argument("--timeout-s", type=float, default=3600.0, help="per training run")
    ap.add_argument("--json", default=None, help="also write the JSON result here")
    args = ap.parse_args(argv)

    names = [f"{p}x{t}" for p, t in args.layouts]
    times: Dict[str, List[float]] = {n: [] for n in names}
    t0 = time.time()
    for r in range(args.rounds):
        for (p, t), name in zip(args.layouts, names):
            s = run_layout(args, p, t)
            times[name].append(s)
            print(f"round {r + 1}: {name} {s:.2f} s a step", file=sys.stderr, flush=True)
    first = statistics.median(times[names[0]])
    rows: List[Dict[str, Any]] = []
    for (p, t), name in zip(args.layouts, names):
        med = statistics.median(times[name])
        rows.append(
            dict(
                layout=name,
                processes=p,
                threads_per_process=t,
                episodes_per_process=EPISODES_PER_STEP // p,
                s_per_step=times[name],
                median_s_per_step=med,
                speed_vs_first=first / med,
            )
        )
    result = dict(
        benchmark="bench_train",
        data=args.data,
        steps=args.steps,
        rounds=args.rounds,
        max_episodes=args.max_episodes,
        max_clip=args.max_clip,
        episodes_per_step=EPISODES_PER_STEP,
        cpus=os.cpu_count(),
        machine=platform.processor() or platform.machine(),
        seconds=round(time.time() - t0, 1),
        rows=rows,
    )
    print(f"atlasvla train, tiny, {EPISODES_PER_STEP} episodes a step, {args.steps} steps a run, {args.rounds} rounds")
    print("| layout (processes x threads) | s a step (median) | each round | speed vs " + names[0] + " |")
    print("| --- | --- | --- | --- |")
    for row in rows:
        each = " / ".join(f"{x:.2f}" for x in row["s_per_step"])
        print(f"| {row['layout']} | {row['median_s_per_step']:.2f} | {each} | {row['speed_vs_first']:.2f}x |")
    emit_json(result, args.json)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
