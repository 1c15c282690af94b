"""Robots per server: how many robots can step at 10 Hz through one ``atlasvla serve`` with p99 <= 100 ms.

    python benchmarks/bench_robots.py                          # bundled checkpoint, search N up to 32
    python benchmarks/bench_robots.py --counts 1,4,8,16 --seconds 8 --json out/bench_robots.json
    python benchmarks/bench_robots.py --sweep-batch 4,8,16,32 --sweep-wait-ms 2,5,10  # batching settings

Each robot is a ``grpc.aio`` client (all in this process, one channel per robot) with its own episode and
``StreamSteps`` stream, stepping at ``--hz`` (10) from its own random start phase. Like a robot whose
``ActionChunkExecutor(mode="open_loop", open_loop_steps=8)`` runs the actions of each chunk for 8 steps, it
sends a full step when ``needs_inference(t)`` and a memory-only step (``memory_only=True``, no actions)
otherwise. A step that is not answered before the next tick delays that robot (ticks it missed are dropped,
as a real control loop would), so the achieved rate falls below ``--hz`` when the server cannot keep up.

Per robot count N it reports the p50 / p99 step latency (client round trip) of the full steps, the memory-only steps
and all steps, the achieved step rate per robot, the mean batch of the server's forward passes, and per kind of step
the p50 of the server's own timing split (queue, preprocess, model, total: the rest of a round trip is transport and
the client). "Robots per server" is the largest N whose p99 over all steps is <= ``--p99-ms`` (100) and whose
achieved rate is >= 95% of ``--hz``: found by doubling N from 1 up to ``--max-robots`` and then bisecting between
the last N that met it and the first that did not. The same search is repeated with every step a full step
(``--no-memory-only`` alone runs only that), which shows what memory-only steps buy.

Each cell also reports the CPU the server process and this load-generating process used over its measured window,
in cores (CPU seconds per second; the server's from /proc, Linux only): the clients share the server's machine, so
this says whether the server was saturated and how much of the machine the load generator took.

The server runs in its own process (``atlasvla serve`` on 127.0.0.1, port 0; the JSON records the runtime and
precision its GetServerInfo reports, so a fallback shows); frames are raw 128 x 128 RGB
(the model's input size, so the server does not resize). Prints a table and a JSON document (also written
to ``--json``).
"""

from __future__ import annotations

import argparse
import asyncio
import os
import platform
import subprocess
import sys
import time
from dataclasses import dataclass, field
from typing import Optional

import numpy as np

# benchmarks/ is on sys.path when run as a script
from _common import ee_pose, emit_json, gemm_roof, start_request, synthetic_frames  # noqa: E402

from atlasvla.training.demo import start_server, stop_server
from atlasvla_client._proto import policy_pb2 as pb
from atlasvla_client._proto import policy_pb2_grpc as pbg
from atlasvla_client.executor import ActionChunkExecutor
from atlasvla_client.images import encode_image
from atlasvla_client.latency import latency_summary

SIZE = 128


def robot_pose(step: int) -> np.ndarray:
    """The robots' end effector: a slow drift that restarts every 200 steps."""
    return ee_pose(step, per_step=(0.0005, -0.0003), cycle=200)


CHUNK = 16
OPEN_LOOP_STEPS = 8


def default_checkpoint() -> str:
    """The bundled checkpoint folder (``atlasvla.model.policy.DEFAULT_CHECKPOINT``)."""
    from atlasvla.model.policy import DEFAULT_CHECKPOINT

    return str(DEFAULT_CHECKPOINT)


# --- inputs ---------------------------------------------------------------------------------------


def process_cpu_s(pid: int) -> Optional[float]:
    """CPU seconds (user + system, every thread) used so far by process ``pid``; None where it cannot be read
    (the process is gone, or no /proc)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()  # after the command name, which may hold spaces
    except OSError:
        return None
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")  # utime, stime (fields 14, 15)


async def cpu_window(t_measure: float, t_end: float, server_pid: Optional[int]) -> dict:
    """The server's and this process's CPU use between ``t_measure`` and ``t_end`` (perf_counter times), in cores."""

    def server_s() -> Optional[float]:
        return None if server_pid is None else process_cpu_s(server_pid)

    await asyncio.sleep(max(0.0, t_measure - time.perf_counter()))
    w0, c0, s0 = time.perf_counter(), time.process_time(), server_s()
    await asyncio.sleep(max(0.0, t_end - time.perf_counter()))
    w1, c1, s1 = time.perf_counter(), time.process_time(), server_s()
    dt = w1 - w0
    server = None if s0 is None or s1 is None else (s1 - s0) / dt
    return dict(server_cores=server, client_cores=(c1 - c0) / dt)


class Payloads:
    """Prebuilt step requests (frame + pose) cycled by step index; a robot copies one and sets its fields."""

    def __init__(self, n: int = 16) -> None:
        self.templates = []
        for i, frame in enumerate(synthetic_frames(n, SIZE, radius=(6.0, 30.0), noise_std=0.0)):
            r = pb.StepRequest()
            encode_image(frame, "raw", out=r.wrist_rgb)
            r.proprio.ee_pose.values.extend(robot_pose(i).reshape(-1).tolist())
            r.proprio.gripper = 0.0
            self.templates.append(r)

    def request(self, episode_id: str, step: int, memory_only: bool) -> pb.StepRequest:
        req = pb.StepRequest()
        req.CopyFrom(self.templates[step % len(self.templates)])
        req.episode_id = episode_id
        req.step_index = step
        req.memory_only = memory_only
        del req.proprio.ee_pose.values[:]
        req.proprio.ee_pose.values.extend(robot_pose(step).reshape(-1).tolist())
        return req


# --- robots ---------------------------------------------------------------------------------------


@dataclass
class RobotLog:
    full_ms: list[float] = field(default_factory=list)
    memory_ms: list[float] = field(default_factory=list)
    batch: list[int] = field(default_factory=list)
    server: dict[str, list[tuple[float, float, float, float]]] = field(
        default_factory=lambda: {"full": [], "memory": []}
    )  # per kind: (queue, preprocess, model, total) ms as the server reported them
    steps: int = 0
    missed_ticks: int = 0


async def robot(
    target: str,
    k: int,
    payloads: Payloads,
    hz: float,
    phase_s: float,
    t_start: float,
    t_measure: float,
    t_end: float,
    memory_only: bool,
    execute: int = OPEN_LOOP_STEPS,
) -> RobotLog:
    """One robot: start an episode, step at ``hz`` on one stream from ``t_start + phase_s`` until ``t_end``;
    steps sent before ``t_measure`` are warm-up and not logged."""
    import grpc

    log = RobotLog()
    period = 1.0 / hz
    executor = ActionChunkExecutor(mode="open_loop", open_loop_steps=execute, chunk_length=CHUNK)
    async with grpc.aio.insecure_channel(target) as ch:
        stub = pbg.PolicyServiceStub(ch)
        eid = (
            await stub.StartEpisode(
                start_request(1000 + k, size=SIZE, focal_px=110.0, robot_id=f"bench-robot-{1000 + k}")
            )
        ).episode_id
        call = stub.StreamSteps()
        tick = t_start + phase_s
        t = 0
        while True:
            now = time.perf_counter()
            if now < tick:
                await asyncio.sleep(tick - now)
            sent = time.perf_counter()
            if sent >= t_end:
                break
            full = executor.needs_inference(t) or not memory_only
            await call.write(payloads.request(eid, t, memory_only=not full))
            resp = await call.read()
            rtt = (time.perf_counter() - sent) * 1e3
            if full:
                executor.add_chunk([a.step_index for a in resp.actions], [list(a.values) for a in resp.actions])
            executor.action_for(t)
            if sent >= t_measure:
                (log.full_ms if full else log.memory_ms).append(rtt)
                log.batch.append(int(resp.timing.batch_size))
                tm, kind = resp.timing, "full" if full else "memory"
                log.server[kind].append((tm.queue_ms, tm.preprocess_ms, tm.model_ms, tm.total_ms))
                log.steps += 1
            t += 1
            tick += period
            late = time.perf_counter() - tick
            if late > 0:  # the answer came after the next tick: drop the ticks it overran
                missed = int(late // period) + 1
                log.missed_ticks += missed if sent >= t_measure else 0
                tick += missed * period
        await call.done_writing()
        while await call.read() is not grpc.aio.EOF:
            pass
        await stub.EndEpisode(pb.EndEpisodeRequest(episode_id=eid))
    return log


async def run_robots(
    target: str,
    n: int,
    payloads: Payloads,
    hz: float,
    warmup_s: float,
    seconds: float,
    memory_only: bool,
    seed: int,
    execute: int = OPEN_LOOP_STEPS,
    server_pid: Optional[int] = None,
) -> dict:
    """One cell: ``n`` robots for ``seconds`` after the warm-up; ``server_pid`` (the server's process, if known)
    adds the server's CPU use to the cell's ``cpu``."""
    rng = np.random.default_rng(seed + n)
    phases = rng.uniform(0.0, execute / hz, size=n)  # random start within one chunk's execution
    t_start = time.perf_counter() + 0.5
    t_measure = t_start + execute / hz + warmup_s
    t_end = t_measure + seconds
    cpu_task = asyncio.create_task(cpu_window(t_measure, t_end, server_pid))
    logs = await asyncio.gather(
        *[
            robot(target, k, payloads, hz, float(phases[k]), t_start, t_measure, t_end, memory_only, execute)
            for k in range(n)
        ]
    )
    cpu = await cpu_task
    full = [v for lg in logs for v in lg.full_ms]
    mem = [v for lg in logs for v in lg.memory_ms]
    batch = [b for lg in logs for b in lg.batch]
    f, m = latency_summary(full, empty=float("nan")), latency_summary(mem, empty=float("nan"))
    a = latency_summary(full + mem, empty=float("nan"))
    steps = sum(lg.steps for lg in logs)
    server = {}
    for kind in ("full", "memory"):
        rows = np.array([r for lg in logs for r in lg.server[kind]], dtype=np.float64).reshape(-1, 4)
        server[kind] = {
            f"{name}_p50_ms": float(np.median(rows[:, i])) if len(rows) else float("nan")
            for i, name in enumerate(("queue", "preprocess", "model", "total"))
        }
    return dict(
        robots=n,
        memory_only=memory_only,
        steps=steps,
        full_steps=len(full),
        memory_only_steps=len(mem),
        rate_per_robot_hz=steps / seconds / n,
        total_steps_per_s=steps / seconds,
        missed_ticks=sum(lg.missed_ticks for lg in logs),
        mean_batch=float(np.mean(batch)) if batch else float("nan"),
        full=dict(p50_ms=f["p50_ms"], p99_ms=f["p99_ms"]),
        memory=dict(p50_ms=m["p50_ms"], p99_ms=m["p99_ms"]),
        all=dict(p50_ms=a["p50_ms"], p99_ms=a["p99_ms"], mean_ms=a["mean_ms"], max_ms=a["max_ms"]),
        server=server,
        cpu=cpu,
    )


def meets(cell: dict, p99_ms: float, hz: float) -> bool:
    return bool(cell["all"]["p99_ms"] <= p99_ms and cell["rate_per_robot_hz"] >= 0.95 * hz)


# --- search -----------------------------------------------------------------------------------------


class Searcher:
    """Runs cells on one server, caching them by (N, memory_only), and finds the largest N meeting the bar."""

    def __init__(
        self, target: str, args: argparse.Namespace, payloads: Payloads, server_pid: Optional[int] = None
    ) -> None:
        self.target, self.args, self.payloads, self.server_pid = target, args, payloads, server_pid
        self.cells: dict[tuple[int, bool], dict] = {}

    def cell(self, n: int, memory_only: bool) -> dict:
        key = (n, memory_only)
        if key not in self.cells:
            a = self.args
            label = "memory-only on" if memory_only else "every step full"
            print(f"  {n:>3} robots, {label} ...", file=sys.stderr, flush=True)
            c = asyncio.run(
                run_robots(
                    self.target,
                    n,
                    self.payloads,
                    a.hz,
                    a.warmup_s,
                    a.seconds,
                    memory_only,
                    a.seed,
                    a.execute_steps,
                    self.server_pid,
                )
            )
            c["meets"] = meets(c, a.p99_ms, a.hz)
            print(
                f"      p99 {c['all']['p99_ms']:.1f} ms, {c['rate_per_robot_hz']:.2f} Hz/robot, "
                f"batch {c['mean_batch']:.2f}: {'ok' if c['meets'] else 'over'}",
                file=sys.stderr,
                flush=True,
            )
            self.cells[key] = c
        return self.cells[key]

    def search(self, memory_only: bool) -> int:
        """Largest N in 1..max_robots meeting the bar (0 if even one robot does not): doubling, then bisection."""
        top = self.args.max_robots
        good, bad = 0, top + 1
        n = 1
        while n <= top:
            if self.cell(n, memory_only)["meets"]:
                good = n
                n = min(2 * n, top) if n < top else top + 1
            else:
                bad = n
                break
        while bad - good > 1:
            mid = (good + bad) // 2
            if self.cell(mid, memory_only)["meets"]:
                good = mid
            else:
                bad = mid
        return good


def serve_args(args: argparse.Namespace, max_batch: int, wait_ms: float) -> list[str]:
    out = ["--max-batch", str(max_batch), "--max-batch-wait-ms", str(wait_ms), "--threads", str(args.threads)]
    out += ["--precision", args.precision, "--inference-workers", str(args.workers)]
    if args.precision == "int8":  # ONNX Runtime only: the export in ATLASVLA_ONNX_DIR (or the cache) must be int8
        out += ["--runtime", "onnx"]
    out += ["--max-episodes", str(max(64, 2 * args.max_robots)), "--log-level", "WARNING", "--drain-grace-s", "2"]
    return out


def served_model(target: str) -> dict:
    """What the server under test runs, from its GetServerInfo (a fallback to another runtime or precision shows)."""
    import grpc

    with grpc.insecure_channel(target) as ch:
        info = pbg.PolicyServiceStub(ch).GetServerInfo(pb.GetServerInfoRequest(), timeout=30)
    return dict(checkpoint_id=info.checkpoint_id, runtime=info.runtime, precision=info.precision)


def sweep(args: argparse.Namespace, payloads: Payloads) -> dict:
    """Robots per server (memory-only on) for each --max-batch x --max-batch-wait-ms setting (searched, or
    the largest of ``--counts`` that meets the bar)."""
    out: dict = {}
    for mb in [int(x) for x in args.sweep_batch.split(",") if x.strip()]:
        for w in [float(x) for x in args.sweep_wait_ms.split(",") if x.strip()]:
            print(f"sweep: --max-batch {mb} --max-batch-wait-ms {w:g}", file=sys.stderr, flush=True)
            proc, target = start_server(
                args.checkpoint, 180, serve_args=serve_args(args, mb, w), stderr=subprocess.DEVNULL
            )
            try:
                model = served_model(target)
                s = Searcher(target, args, payloads, proc.pid)
                if args.counts:  # fixed counts: the largest that met the bar
                    for n in [int(x) for x in args.counts.split(",") if x.strip()]:
                        s.cell(n, True)
                    best = max([n for (n, _), c in s.cells.items() if c["meets"]], default=0)
                else:
                    best = s.search(memory_only=True)
                out[f"{mb}/{w:g}"] = dict(
                    max_batch=mb,
                    max_batch_wait_ms=w,
                    robots_per_server=best,
                    served=model,
                    cells=[s.cells[k] for k in sorted(s.cells)],
                )
            finally:
                stop_server(proc)
    return out


def print_table(title: str, cells: list[dict]) -> None:
    print(title)
    hdr = (
        f"{'robots':>6} {'full p50':>9} {'full p99':>9} {'mem p50':>8} {'mem p99':>8} {'all p50':>8} {'all p99':>8}"
        f" {'Hz/robot':>9} {'steps/s':>8} {'batch':>6} {'server cores':>12} {'client cores':>12}  p99<=bar"
    )
    print(hdr)
    for c in cells:
        srv = c["cpu"]["server_cores"]
        print(
            f"{c['robots']:>6} {c['full']['p50_ms']:>9.1f} {c['full']['p99_ms']:>9.1f} {c['memory']['p50_ms']:>8.1f}"
            f" {c['memory']['p99_ms']:>8.1f} {c['all']['p50_ms']:>8.1f} {c['all']['p99_ms']:>8.1f}"
            f" {c['rate_per_robot_hz']:>9.2f} {c['total_steps_per_s']:>8.1f} {c['mean_batch']:>6.2f}"
            f" {'n/a' if srv is None else f'{srv:.2f}':>12} {c['cpu']['client_cores']:>12.2f}"
            f"  {'yes' if c['meets'] else 'no'}"
        )


def main(argv: Optional[list[str]] = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--checkpoint", default=None, help="checkpoint folder (default: the bundled one)")
    ap.add_argument("--hz", type=float, default=10.0, help="control rate of every robot")
    ap.add_argument("--p99-ms", type=float, default=100.0, help="the latency bar")
    ap.add_argument(
        "--execute-steps",
        type=int,
        default=OPEN_LOOP_STEPS,
        help="actions each robot executes per chunk (the issue's 8; the bundled checkpoint's execute_steps is 16)",
    )
    ap.add_argument("--seconds", type=float, default=8.0, help="measured seconds per cell")
    ap.add_argument("--warmup-s", type=float, default=1.0, help="unmeasured seconds per cell after the first chunk")
    ap.add_argument("--max-robots", type=int, default=32, help="upper bound of the search")
    ap.add_argument("--counts", default="", help="measure these counts instead of searching, e.g. 1,4,8,16")
    ap.add_argument("--no-memory-only", action="store_true", help="only the every-step-full case")
    ap.add_argument("--sweep-only", action="store_true", help="skip the default-settings runs, only --sweep-*")
    ap.add_argument("--max-batch", type=int, default=None, help="server --max-batch (default: the server's)")
    ap.add_argument("--max-batch-wait-ms", type=float, default=None, help="server --max-batch-wait-ms")
    ap.add_argument("--sweep-batch", default="", help="also measure each of these --max-batch values")
    ap.add_argument("--sweep-wait-ms", default="", help="... and each of these --max-batch-wait-ms values")
    ap.add_argument("--threads", type=int, default=1, help="server torch threads")
    ap.add_argument(
        "--precision",
        default="float32",
        choices=["float32", "bfloat16", "int8"],
        help="server --precision (int8: --runtime onnx over an int8 export in ATLASVLA_ONNX_DIR)",
    )
    ap.add_argument("--workers", type=int, default=1, help="server --inference-workers")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", default=None, help="also write the JSON result here")
    args = ap.parse_args(argv)
    if args.checkpoint is None:
        args.checkpoint = default_checkpoint()
    if args.max_batch is None or args.max_batch_wait_ms is None:
        from atlasvla.server.settings import ServerSettings

        defaults = ServerSettings()
        args.max_batch = args.max_batch or defaults.max_batch
        if args.max_batch_wait_ms is None:
            args.max_batch_wait_ms = defaults.max_batch_wait_ms
    payloads = Payloads()
    result: dict = dict(
        benchmark="bench_robots",
        checkpoint=os.path.basename(os.path.normpath(args.checkpoint)),
        frame=f"{SIZE}x{SIZE} raw",
        hz=args.hz,
        p99_bar_ms=args.p99_ms,
        open_loop_steps=args.execute_steps,
        chunk_length=CHUNK,
        seconds_per_cell=args.seconds,
        max_batch=args.max_batch,
        max_batch_wait_ms=args.max_batch_wait_ms,
        threads=args.threads,
        precision=args.precision,
        inference_workers=args.workers,
        cpu_count=os.cpu_count(),
        python=platform.python_version(),
        load_avg_start=list(os.getloadavg()),
        gemm_roof_gflops_start=gemm_roof(1)["wall"],
    )
    modes = [] if args.sweep_only else [False] if args.no_memory_only else [True, False]
    proc, target = (
        (None, "")
        if not modes
        else start_server(
            args.checkpoint,
            180,
            serve_args=serve_args(args, args.max_batch, args.max_batch_wait_ms),
            stderr=subprocess.DEVNULL,
        )
    )
    try:
        if proc is not None:
            result["served"] = served_model(target)
        s = Searcher(target, args, payloads, None if proc is None else proc.pid)
        for mo in modes:
            key = "memory_only" if mo else "every_step_full"
            print(f"{key}:", file=sys.stderr, flush=True)
            if args.counts:
                for n in [int(x) for x in args.counts.split(",") if x.strip()]:
                    s.cell(n, mo)
                ok = [n for (n, m), c in s.cells.items() if m == mo and c["meets"]]
                result[f"robots_per_server_{key}"] = max(ok) if ok else 0
            else:
                result[f"robots_per_server_{key}"] = s.search(mo)
            result[key] = [s.cells[k] for k in sorted(s.cells) if k[1] == mo]
    finally:
        if proc is not None:
            stop_server(proc)
    if args.sweep_batch and args.sweep_wait_ms:
        result["sweep"] = sweep(args, payloads)
    result["load_avg_end"] = list(os.getloadavg())
    result["gemm_roof_gflops_end"] = gemm_roof(1)["wall"]

    print()
    print(
        f"AtlasVLA robots per server: {result['checkpoint']}, {result['frame']} frames at {args.hz:g} Hz, "
        f"open loop {args.execute_steps} of {CHUNK}, --max-batch {args.max_batch} --max-batch-wait-ms "
        f"{args.max_batch_wait_ms:g}, {args.threads} torch thread(s), {os.cpu_count()} CPUs; ms are client round trips"
    )
    print(
        f"one-thread fp32 1024^3 matmul: {result['gemm_roof_gflops_start']:.0f} GFLOP/s before, "
        f"{result['gemm_roof_gflops_end']:.0f} after (a drop means other work shared the machine)"
    )
    for mo in modes:
        key = "memory_only" if mo else "every_step_full"
        print()
        print_table(
            f"{key.replace('_', ' ')}: robots per server (p99 <= {args.p99_ms:g} ms at >= 95% of {args.hz:g} Hz) = "
            f"{result[f'robots_per_server_{key}']}",
            result[key],
        )
    if "sweep" in result:
        print()
        print(
            f"{'max batch':>9} {'wait ms':>8} {'robots':>7}   per measured N: p99 ms / Hz per robot / mean batch"
            " / server cores"
        )
        for v in result["sweep"].values():
            cells = "  ".join(
                f"N={c['robots']}: {c['all']['p99_ms']:.0f}/{c['rate_per_robot_hz']:.1f}/{c['mean_batch']:.1f}/"
                + ("n/a" if c["cpu"]["server_cores"] is None else f"{c['cpu']['server_cores']:.2f}")
                for c in v["cells"]
            )
            print(f"{v['max_batch']:>9} {v['max_batch_wait_ms']:>8g} {v['robots_per_server']:>7}   {cells}")
    print()
    emit_json(result, args.json)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
