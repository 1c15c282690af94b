"""Service benchmark: gRPC streaming overhead vs in-process stepping, and batching throughput.

    python benchmarks/bench_service.py                    # tiny preset, 224x224 JPEG frames, loopback
    python benchmarks/bench_service.py --steps 200 --json out/bench_service.json

Measures, with the server in its own process (``atlasvla serve`` on 127.0.0.1, port 0):

1. latency: one episode over ``StreamSteps``: client round-trip p50/p99 per step, against
   ``policy.step`` called in-process on the same (already decoded) frames. The difference is the
   gRPC + JPEG decode + validation + batcher overhead (target: <= 3 ms at p50);
2. throughput: 1, 4 and 8 concurrent episodes (one stream each, closed loop) in steps/s, with batching
   on (``--max-batch 8``) and off (``--max-batch 1``) (target: >= 2.5x at 8 episodes).

Prints a table and a JSON document (also written to ``--json`` if given).
"""

from __future__ import annotations

import argparse
import asyncio
import gc
import os
import platform
import subprocess
import sys
import time
from typing import Optional

import numpy as np

# benchmarks/ is on sys.path when run as a script
from _common import SIZE, ee_pose, emit_json, hand_to_camera, start_request, summary, synthetic_frames  # noqa: E402

from atlasvla.training.demo import start_server, stop_server
from atlasvla_client._proto import policy_pb2 as pb
from atlasvla_client._proto import policy_pb2_grpc as pbg
from atlasvla_client.images import encode_image

# --- inputs ---------------------------------------------------------------------------------------


def step_requests(jpegs: list[bytes], n: int) -> list[pb.StepRequest]:
    """Step payloads without an episode id (filled in per episode)."""
    reqs = []
    for i in range(n):
        r = pb.StepRequest(step_index=i)
        r.wrist_rgb.jpeg = jpegs[i % len(jpegs)]
        r.proprio.ee_pose.values.extend(ee_pose(i).reshape(-1).tolist())
        r.proprio.gripper = 0.0
        reqs.append(r)
    return reqs


# --- in-process baseline --------------------------------------------------------------------------


class InProcessPolicy:
    """The same tiny policy in this process, stepped on the already-decoded frames (the baseline)."""

    def __init__(self, frames_rgb: list[np.ndarray], threads: int) -> None:
        import torch

        from atlasvla.model.policy import AtlasPolicy, EpisodeSpec, Observation

        torch.set_num_threads(threads)
        self.Observation = Observation
        self.frames = frames_rgb
        self.policy = AtlasPolicy.from_preset("tiny", seed=0)
        spec = EpisodeSpec(
            instruction="put the red cube in the bowl",
            fx=200.0,
            fy=200.0,
            cx=SIZE / 2,
            cy=SIZE / 2,
            width=SIZE,
            height=SIZE,
            hand_to_camera=hand_to_camera(),
            seed=0,
        )
        self.state = self.policy.new_state([spec])
        cfg = self.policy.config
        self.info = dict(preset=cfg.preset, image_size=cfg.image_size, checkpoint_id=self.policy.checkpoint_id)

    def step(self, i: int) -> float:
        obs = self.Observation(
            rgb=self.frames[i % len(self.frames)], ee_pose=ee_pose(i), gripper=0.0, step=i, depth=None
        )
        t0 = time.perf_counter()
        out = self.policy.step(self.state, [obs])
        dt = (time.perf_counter() - t0) * 1e3
        self.state = out.state
        return dt

    def close(self) -> None:
        del self.policy, self.state
        gc.collect()


# --- server process -------------------------------------------------------------------------------


class ServerProcess:
    """``atlasvla serve`` (tiny preset, 127.0.0.1, port 0) in its own process with these batching settings."""

    def __init__(self, max_batch: int, max_wait_ms: float, threads: int) -> None:
        args = [
            "--preset",
            "tiny",
            "--max-batch",
            str(max_batch),
            "--max-batch-wait-ms",
            str(max_wait_ms),
            "--threads",
            str(threads),
            "--max-episodes",
            "64",
            "--log-level",
            "WARNING",
            "--drain-grace-s",
            "2",
        ]
        self.proc, self.target = start_server(None, 120, serve_args=args, stderr=subprocess.DEVNULL)

    def close(self) -> None:
        stop_server(self.proc)


async def _timed_step(call, template: pb.StepRequest, episode_id: str) -> tuple[pb.StepResponse, float]:
    """Sends a copy of ``template`` for ``episode_id`` on an open StreamSteps ``call``: (response, round trip ms)."""
    req = pb.StepRequest()
    req.CopyFrom(template)
    req.episode_id = episode_id
    t0 = time.perf_counter()
    await call.write(req)
    resp = await call.read()
    return resp, (time.perf_counter() - t0) * 1e3


async def _episode_stream(
    stub,
    seed: int,
    reqs: list[pb.StepRequest],
    rtts: Optional[list],
    server_t: Optional[list],
    start_evt: Optional[asyncio.Event] = None,
    after_first: Optional[asyncio.Barrier] = None,
):
    eid = (await stub.StartEpisode(start_request(seed))).episode_id
    call = stub.StreamSteps()
    t_first_done = None
    for i, base in enumerate(reqs):
        resp, dt = await _timed_step(call, base, eid)
        if rtts is not None:
            rtts.append(dt)
        if server_t is not None:
            server_t.append(
                (
                    resp.timing.queue_ms,
                    resp.timing.preprocess_ms,
                    resp.timing.model_ms,
                    resp.timing.total_ms,
                    resp.timing.batch_size,
                )
            )
        if i == 0 and after_first is not None:
            await after_first.wait()  # all episodes warmed up: start the clock together
            t_first_done = time.perf_counter()
    await call.done_writing()
    await stub.EndEpisode(pb.EndEpisodeRequest(episode_id=eid))
    return t_first_done


async def bench_latency(target: str, reqs: list[pb.StepRequest], warmup: int, inproc: InProcessPolicy) -> dict:
    """One episode over the stream, interleaved step by step with the in-process baseline on the same
    frames and poses, so both see the same machine conditions (the server idles while the baseline runs)."""
    import grpc

    rtts, server_t, base = [], [], []
    async with grpc.aio.insecure_channel(target) as ch:
        stub = pbg.PolicyServiceStub(ch)
        eid = (await stub.StartEpisode(start_request(0))).episode_id
        call = stub.StreamSteps()
        for i, template in enumerate(reqs):
            resp, dt = await _timed_step(call, template, eid)
            rtts.append(dt)
            t = resp.timing
            server_t.append((t.queue_ms, t.preprocess_ms, t.model_ms, t.total_ms))
            base.append(inproc.step(i))
        await call.done_writing()
        await stub.EndEpisode(pb.EndEpisodeRequest(episode_id=eid))
    rtts, server_t, base = rtts[warmup:], np.asarray(server_t[warmup:]), base[warmup:]
    # paired, per step: round trip minus the server's forward time for that same step. Insensitive to
    # model-time noise; an upper bound on the overhead (it also counts the model's own resize/normalise).
    paired = np.asarray(rtts) - server_t[:, 2]
    rt, pair, inp = summary(rtts), summary(paired), summary(base)
    stream = dict(
        p50_ms=rt["p50_ms"],
        p99_ms=rt["p99_ms"],
        mean_ms=rt["mean_ms"],
        n=len(rtts),
        paired_overhead_p50_ms=pair["p50_ms"],
        paired_overhead_p99_ms=pair["p99_ms"],
        server_queue_p50_ms=summary(server_t[:, 0])["p50_ms"],
        server_preprocess_p50_ms=summary(server_t[:, 1])["p50_ms"],
        server_model_p50_ms=summary(server_t[:, 2])["p50_ms"],
        server_total_p50_ms=summary(server_t[:, 3])["p50_ms"],
    )
    in_process = dict(p50_ms=inp["p50_ms"], p99_ms=inp["p99_ms"], mean_ms=inp["mean_ms"], n=len(base), **inproc.info)
    return dict(stream=stream, in_process=in_process)


async def bench_throughput(target: str, reqs: list[pb.StepRequest], episodes: int) -> dict:
    import grpc

    async with grpc.aio.insecure_channel(target) as ch:
        stub = pbg.PolicyServiceStub(ch)
        barrier = asyncio.Barrier(episodes)
        server_t: list = []
        t0s = await asyncio.gather(
            *[_episode_stream(stub, 100 + k, reqs, None, server_t, after_first=barrier) for k in range(episodes)]
        )
        t_end = time.perf_counter()
    t_start = min(t0s)
    timed_steps = episodes * (len(reqs) - 1)
    wall = t_end - t_start
    batch = [b for (_, _, _, _, b) in server_t]
    return dict(
        episodes=episodes,
        steps=timed_steps,
        wall_s=wall,
        steps_per_s=timed_steps / wall,
        mean_batch=float(np.mean(batch)),
        max_batch=int(np.max(batch)),
    )


def main(argv: Optional[list[str]] = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--steps", type=int, default=100, help="timed steps of the latency episode")
    ap.add_argument("--warmup", type=int, default=5)
    ap.add_argument("--throughput-steps", type=int, default=16, help="steps per episode in the throughput runs")
    ap.add_argument("--episodes", default="1,4,8", help="concurrent episodes to measure")
    ap.add_argument("--repeats", type=int, default=3, help="throughput runs per cell (the median is reported)")
    ap.add_argument("--max-batch", type=int, default=8, help="batching-on setting")
    ap.add_argument("--max-batch-wait-ms", type=float, default=10.0)
    ap.add_argument("--threads", type=int, default=1, help="torch threads (server and in-process)")
    ap.add_argument("--jpeg-quality", type=int, default=90)
    ap.add_argument("--json", default=None, help="also write the JSON result here")
    args = ap.parse_args(argv)
    # same OpenMP policy as `atlasvla serve` (see atlasvla.server.serve._quiet_openmp), before torch loads
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

    frames = synthetic_frames(16)
    jpegs = [encode_image(f, "jpeg", quality=args.jpeg_quality).jpeg for f in frames]
    # the in-process baseline gets exactly the pixels the server decodes
    from atlasvla_client.images import decode_image

    decoded = [decode_image(pb.Image(jpeg=j), expected_hw=(SIZE, SIZE)) for j in jpegs]
    n_lat = args.warmup + args.steps
    lat_reqs = step_requests(jpegs, n_lat)
    thr_reqs = step_requests(jpegs, args.throughput_steps + 1)
    counts = [int(x) for x in args.episodes.split(",") if x.strip()]

    result: dict = dict(
        benchmark="bench_service",
        frame=f"{SIZE}x{SIZE} JPEG q{args.jpeg_quality}",
        mean_jpeg_bytes=int(np.mean([len(j) for j in jpegs])),
        threads=args.threads,
        max_batch_wait_ms=args.max_batch_wait_ms,
        cpu_count=os.cpu_count(),
        python=platform.python_version(),
        omp_wait_policy=os.environ.get("OMP_WAIT_POLICY"),
        load_avg_start=list(os.getloadavg()),
    )
    inproc = InProcessPolicy(decoded, args.threads)

    throughput: dict = {}
    servers = {
        "batching_on": ServerProcess(args.max_batch, args.max_batch_wait_ms, args.threads),
        "batching_off": ServerProcess(1, args.max_batch_wait_ms, args.threads),
    }
    try:
        print(f"stream latency vs in-process, {n_lat} steps interleaved ...", file=sys.stderr, flush=True)
        result.update(asyncio.run(bench_latency(servers["batching_on"].target, lat_reqs, args.warmup, inproc)))
        inproc.close()
        # on / off alternate cell by cell and repeat, so slow drifts of a shared machine hit both alike
        runs: dict = {}
        for rep in range(args.repeats):
            for n in counts:
                for label, srv in servers.items():
                    print(f"throughput rep {rep + 1}/{args.repeats} {label} x{n} ...", file=sys.stderr, flush=True)
                    runs.setdefault(label, {}).setdefault(str(n), []).append(
                        asyncio.run(bench_throughput(srv.target, thr_reqs, n))
                    )
        for label, per_n in runs.items():
            for n, rs in per_n.items():
                order = np.argsort([r["steps_per_s"] for r in rs])
                med = dict(rs[int(order[len(rs) // 2])])  # the median run
                med["steps_per_s_runs"] = [r["steps_per_s"] for r in rs]
                throughput.setdefault(label, {})[n] = med
    finally:
        for srv in servers.values():
            srv.close()
    result["throughput"] = throughput
    result["load_avg_end"] = list(os.getloadavg())
    result["overhead_p50_ms"] = result["stream"]["p50_ms"] - result["in_process"]["p50_ms"]
    result["overhead_p99_ms"] = result["stream"]["p99_ms"] - result["in_process"]["p99_ms"]
    result["speedup"] = {
        str(n): throughput["batching_on"][str(n)]["steps_per_s"] / throughput["batching_off"][str(n)]["steps_per_s"]
        for n in counts
    }
    result["targets"] = dict(
        overhead_p50_le_3ms=result["overhead_p50_ms"] <= 3.0,
        paired_overhead_p50_le_3ms=result["stream"]["paired_overhead_p50_ms"] <= 3.0,
        speedup_at_8_ge_2_5x=(result["speedup"].get("8", 0.0) >= 2.5) if "8" in result["speedup"] else None,
    )

    ip, st = result["in_process"], result["stream"]
    print()
    print(
        f"AtlasVLA service benchmark: tiny preset (model input {ip['image_size']}), {result['frame']} "
        f"(~{result['mean_jpeg_bytes']} B), loopback, {args.threads} torch threads, {os.cpu_count()} CPUs"
    )
    print(f"{'latency (1 episode)':<34}{'p50 ms':>10}{'p99 ms':>10}")
    print(f"{'in-process policy.step':<34}{ip['p50_ms']:>10.2f}{ip['p99_ms']:>10.2f}")
    print(f"{'StreamSteps round trip':<34}{st['p50_ms']:>10.2f}{st['p99_ms']:>10.2f}")
    print(
        f"{'overhead (stream - in-process)':<34}{result['overhead_p50_ms']:>10.2f}{result['overhead_p99_ms']:>10.2f}"
        f"   target p50 <= 3 ms: {'met' if result['targets']['overhead_p50_le_3ms'] else 'NOT met'}"
    )
    paired_label = "paired overhead (rtt - model)"
    print(f"{paired_label:<34}{st['paired_overhead_p50_ms']:>10.2f}{st['paired_overhead_p99_ms']:>10.2f}")
    print(
        f"  server side p50: queue {st['server_queue_p50_ms']:.2f} ms, preprocess {st['server_preprocess_p50_ms']:.2f}"
        f" ms, model {st['server_model_p50_ms']:.2f} ms, total {st['server_total_p50_ms']:.2f} ms"
    )
    print()
    print(f"{'throughput (steps/s)':<22}" + "".join(f"{f'{n} ep':>12}" for n in counts))
    for label in ("batching_off", "batching_on"):
        row = throughput[label]
        print(f"{label.replace('_', ' '):<22}" + "".join(f"{row[str(n)]['steps_per_s']:>12.1f}" for n in counts))
    print(
        f"{'mean batch (on)':<22}"
        + "".join(f"{throughput['batching_on'][str(n)]['mean_batch']:>12.2f}" for n in counts)
    )
    print(
        f"{'speedup':<22}"
        + "".join(f"{result['speedup'][str(n)]:>11.2f}x" for n in counts)
        + (
            f"   target >= 2.5x at 8: {'met' if result['targets']['speedup_at_8_ge_2_5x'] else 'NOT met'}"
            if "8" in result["speedup"]
            else ""
        )
    )
    print()
    emit_json(result, args.json)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
