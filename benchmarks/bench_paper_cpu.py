"""The `paper` preset at its real size, served by `atlasvla serve` on this machine's CPU, through a real client.

    python benchmarks/openvla_fixture.py --out /data/openvla-7b        # 15.1 GB, random bfloat16 (never committed)
    python benchmarks/bench_paper_cpu.py --openvla /data/openvla-7b --json benchmarks/results/bench_paper_cpu.json

It starts `atlasvla serve --preset paper --openvla-weights DIR --precision bfloat16` (or `--checkpoint DIR`),
samples the server's resident memory from /proc (VmRSS every --sample-s, and the kernel's high-water mark VmHWM)
and reports:
- time to SERVING (process start -> health SERVING) and the server's own load time;
- peak RSS while loading (VmHWM at SERVING) and after serving (VmHWM at the end), against the bound of the issue:
  1.15 x the served weights' bytes + one episode's state (both counted from the model on the meta device);
- seconds per step: `--steps` steps of one episode, then (`--batch2`) two episodes stepped at once, which the
  server batches; every chunk checked to be 16 x 7 and finite;
- a snapshot: SIGTERM drains the server with `--state-dir`, the snapshot's size and write time (from the log);
  `--resume` then starts a second server on that folder and steps the resumed episode once.
The JSON holds every figure; a table is printed. Tested on a reduced model by tests/model/test_paper_serving.py.
"""

from __future__ import annotations

import argparse
import os
import re
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import emit_json  # noqa: E402

GiB = 1024**3


def proc_memory(pid: int) -> dict[str, int]:
    """VmRSS and VmHWM of a process, bytes ({} once it is gone)."""
    out: dict[str, int] = {}
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            key, _, rest = line.partition(":")
            if key in ("VmRSS", "VmHWM"):
                out[key] = int(rest.split()[0]) * 1024
    except OSError:
        return {}
    return out


class RssSampler:
    """VmRSS of a process every `period` s on a thread: `peak()` of the samples since `mark()`."""

    def __init__(self, pid: int, period: float) -> None:
        self.pid, self.period = pid, period
        self.samples: list[tuple[float, int]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            m = proc_memory(self.pid)
            if "VmRSS" in m:
                self.samples.append((time.monotonic(), m["VmRSS"]))
            self._stop.wait(self.period)

    def peak(self, since: float = 0.0) -> int:
        return max((r for t, r in self.samples if t >= since), default=0)

    def stop(self) -> None:
        self._stop.set()
        self._thread.join()


def model_bytes(args: argparse.Namespace) -> dict[str, int]:
    """The served weights' bytes and one episode's state bytes, counted on the meta device (nothing read)."""
    import torch

    from atlasvla.model.checkpoint import read_config
    from atlasvla.model.loading import empty_network
    from atlasvla.model.openvla import config_for
    from atlasvla.model.policy import PRECISIONS

    cfg = read_config(args.checkpoint)[0] if args.checkpoint else config_for(args.openvla)
    model = empty_network(cfg, PRECISIONS[args.precision])
    weights = sum(t.numel() * t.element_size() for t in model.state_dict().values())
    mem = model.empty_memory(1, device="meta")
    state = 0
    for part in (mem.world, mem.ego):
        for v in vars(part).values():
            if isinstance(v, torch.Tensor):
                state += v.numel() * v.element_size()
    return {"weights": int(weights), "episode_state": int(state)}


def serve_command(args: argparse.Namespace, state_dir: str) -> list[str]:
    exe = str(Path(sys.executable).with_name("atlasvla"))
    cmd = [exe, "serve", "--port", "0", "--metrics-port", "-1", "--threads", str(args.threads)]
    cmd += ["--precision", args.precision, "--state-dir", state_dir, "--max-batch", "2"]
    cmd += ["--warm-up", "false", "--drain-grace-s", str(args.drain_grace_s)]
    if args.checkpoint:
        cmd += ["--checkpoint", args.checkpoint]
    else:
        cmd += ["--preset", "paper", "--openvla-weights", args.openvla]
    return cmd


class Server:
    """`atlasvla serve` as a child process, its output read on a thread."""

    def __init__(self, cmd: list[str], env: dict[str, str]) -> None:
        self.t0 = time.monotonic()
        self.proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
        self.lines: list[str] = []
        self.address = ""
        self.ready_at: float | None = None
        self._listening = threading.Event()
        self._ready = threading.Event()
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.lines.append(line.rstrip())
            m = re.match(r"atlasvla serve: listening on (\S+)", line)
            if m:
                self.address = m.group(1)
                self._listening.set()
            if line.startswith("atlasvla serve: ready"):
                self.ready_at = time.monotonic()
                self._ready.set()
        self._listening.set()
        self._ready.set()

    def wait_ready(self, timeout: float) -> float:
        if not self._ready.wait(timeout) or self.ready_at is None:
            raise RuntimeError("the server did not become ready:\n" + "\n".join(self.lines[-30:]))
        return self.ready_at - self.t0

    def log_figure(self, pattern: str) -> float | None:
        for line in self.lines:
            m = re.search(pattern, line)
            if m:
                return float(m.group(1))
        return None

    def stop(self, timeout: float) -> int:
        self.proc.send_signal(signal.SIGTERM)
        try:
            return self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            return self.proc.wait()


def _frame(rng: np.random.Generator, t: int, size: int) -> Any:
    from atlasvla_client import StepInput

    pose = np.eye(4)
    pose[:3, 3] = [0.45, 0.0, 0.3 - 0.002 * t]
    pose[:3, :3] = np.diag([1.0, -1.0, -1.0])  # looking down at a table
    depth = np.full((size, size), 0.3, np.float32) + rng.normal(0, 0.005, (size, size)).astype(np.float32)
    rgb = rng.integers(0, 256, (size, size, 3), dtype=np.uint8)
    return StepInput(t, rgb, ee_pose=pose, gripper=0.0, depth=depth)


def _check_chunk(r: Any) -> None:
    a = np.asarray(r.actions)
    if a.shape != (16, 7) or not np.isfinite(a).all():
        raise RuntimeError(f"step {r.step_index}: actions {a.shape}, finite {bool(np.isfinite(a).all())}")


def start(client: Any, size: int, seed: int) -> Any:
    f = size / 2 / np.tan(np.radians(30))
    intr = dict(fx=f, fy=f, cx=size / 2, cy=size / 2, width=size, height=size)
    return client.start_episode("put the red cube in the tray", intr, np.eye(4), seed=seed)


def run(args: argparse.Namespace) -> dict[str, Any]:
    from atlasvla_client import PolicyClient

    size = 224
    state_dir = args.state_dir or tempfile.mkdtemp(prefix="bench-paper-state-")
    env = dict(os.environ, OMP_NUM_THREADS=str(args.threads))
    counted = model_bytes(args)
    bound = 1.15 * counted["weights"] + counted["episode_state"]
    out: dict[str, Any] = {
        "source": {"checkpoint": args.checkpoint} if args.checkpoint else {"openvla_weights": args.openvla},
        "precision": args.precision,
        "threads": args.threads,
        "bytes": counted,
        "rss_bound_bytes": int(bound),
        "host": {"cpus": os.cpu_count(), "mem_total_bytes": _mem_total()},
    }
    server = Server(serve_command(args, state_dir), env)
    sampler = RssSampler(server.proc.pid, args.sample_s)
    try:
        out["time_to_serving_s"] = server.wait_ready(args.load_timeout_s)
        out["load_s"] = server.log_figure(r"model ready in ([0-9.]+) s")
        out["peak_rss_loading_bytes"] = proc_memory(server.proc.pid).get("VmHWM", 0)
        t_ready = time.monotonic()
        client = PolicyClient(server.address, timeout_s=args.step_timeout_s, retries=0)
        rng = np.random.default_rng(0)
        ep = start(client, size, seed=1)
        steps = []
        for t in range(args.steps):
            r = client.step(ep.episode_id, _frame(rng, t, size))
            _check_chunk(r)
            steps.append({"round_trip_s": r.round_trip_ms / 1e3, "model_s": r.timing["model_ms"] / 1e3})
        out["one_episode"] = steps
        if args.batch2:
            ep2 = start(client, size, seed=2)
            results: dict[str, Any] = {}

            def step2(eid: str, t: int) -> None:
                results[eid] = client.step(eid, _frame(np.random.default_rng(t), t, size))

            threads = [
                threading.Thread(target=step2, args=(ep.episode_id, args.steps)),
                threading.Thread(target=step2, args=(ep2.episode_id, 0)),
            ]
            t0 = time.perf_counter()
            for th in threads:
                th.start()
            for th in threads:
                th.join()
            wall = time.perf_counter() - t0
            for r in results.values():
                _check_chunk(r)
            out["two_episodes"] = {
                "wall_s": wall,
                "batch_sizes": sorted(int(r.timing["batch_size"]) for r in results.values()),
                "model_s": max(r.timing["model_ms"] for r in results.values()) / 1e3,
            }
        out["peak_rss_serving_bytes"] = max(sampler.peak(t_ready), 0)
        client.close()
    finally:
        code = server.stop(args.drain_grace_s + 120)
        out["peak_rss_bytes"] = sampler.peak()
        sampler.stop()
    out["drain_exit"] = code
    snaps = sorted(Path(state_dir).rglob("*"))
    out["snapshot"] = {
        "files": len([p for p in snaps if p.is_file()]),
        "bytes": sum(p.stat().st_size for p in snaps if p.is_file()),
        "write_s": server.log_figure(r"wrote \d+ episode snapshot\(s\) to \S+ in ([0-9.]+) s"),
    }
    if args.resume:
        again = Server(serve_command(args, state_dir), env)
        try:
            again.wait_ready(args.load_timeout_s)
            client = PolicyClient(again.address, timeout_s=args.step_timeout_s, retries=0)
            t = args.steps + (1 if args.batch2 else 0)
            r = client.step(ep.episode_id, _frame(rng, t, size))
            _check_chunk(r)
            out["resume"] = {
                "resumed_step": r.step_index,
                "world_tokens": int(r.memory["world_tokens"]),
                "model_s": r.timing["model_ms"] / 1e3,
            }
            client.close()
        finally:
            again.stop(args.drain_grace_s + 120)
    out["within_bound"] = out["peak_rss_bytes"] <= bound
    out["log_tail"] = server.lines[-12:]
    return out


def _mem_total() -> int:
    for line in Path("/proc/meminfo").read_text().splitlines():
        if line.startswith("MemTotal:"):
            return int(line.split()[1]) * 1024
    return 0


def table(r: dict[str, Any]) -> str:
    gb = lambda b: f"{b / 1e9:.2f} GB"  # noqa: E731
    rows = [
        ("served weights", gb(r["bytes"]["weights"])),
        ("one episode's state", f"{r['bytes']['episode_state'] / 1e6:.1f} MB"),
        ("RSS bound (1.15 x weights + state)", gb(r["rss_bound_bytes"])),
        ("time to SERVING", f"{r['time_to_serving_s']:.1f} s (load {r['load_s']} s)"),
        ("peak RSS while loading (VmHWM)", gb(r["peak_rss_loading_bytes"])),
        ("peak RSS, whole run (sampled)", gb(r["peak_rss_bytes"])),
    ]
    for i, s in enumerate(r.get("one_episode", [])):
        rows.append((f"step {i}, one episode", f"{s['model_s']:.1f} s model, {s['round_trip_s']:.1f} s round trip"))
    if "two_episodes" in r:
        t = r["two_episodes"]
        rows.append(("two episodes at once", f"{t['wall_s']:.1f} s wall, batches {t['batch_sizes']}"))
    s = r["snapshot"]
    rows.append(("snapshot on drain", f"{s['bytes'] / 1e6:.1f} MB in {s['files']} files, {s['write_s']} s"))
    if "resume" in r:
        res = r["resume"]
        rows.append(("resumed episode's next step", f"step {res['resumed_step']}, {res['model_s']:.1f} s"))
    w = max(len(a) for a, _ in rows)
    return "\n".join(f"{a:<{w}}  {b}" for a, b in rows)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--openvla", help="an OpenVLA-7B folder (benchmarks/openvla_fixture.py writes one)")
    src.add_argument("--checkpoint", help="a trained paper checkpoint folder (sharded)")
    p.add_argument("--precision", default="bfloat16", choices=("bfloat16", "float32"))
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--steps", type=int, default=2, help="steps of the first episode")
    p.add_argument("--batch2", action="store_true", help="then two episodes stepped at once")
    p.add_argument("--resume", action="store_true", help="restart on the snapshot and step the resumed episode")
    p.add_argument("--state-dir", default="", help="snapshot folder (default: a new temporary one)")
    p.add_argument("--sample-s", type=float, default=0.2)
    p.add_argument("--load-timeout-s", type=float, default=1800)
    p.add_argument("--step-timeout-s", type=float, default=1800)
    p.add_argument("--drain-grace-s", type=float, default=600)
    p.add_argument("--json", default="")
    args = p.parse_args(argv)
    result = run(args)
    emit_json(result, args.json or None)
    print(table(result))
    return 0 if result["within_bound"] else 1


if __name__ == "__main__":
    sys.exit(main())
