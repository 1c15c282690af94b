"""Serving overhead: what the service adds to a step on top of the model, against two transport floors.

    python benchmarks/bench_overhead.py --openpi-python /tmp/openpi-venv/bin/python
    python benchmarks/bench_overhead.py --steps 300 --json out/bench_overhead.json

For a raw 224 x 224 frame and a JPEG 224 x 224 frame, one episode streams ``--steps`` full steps through
``StreamSteps`` of ``atlasvla serve`` (its own process, the bundled checkpoint). The overhead of a step is its
client round trip minus the model time the server reports for it (``timing.model_ms``): decoding and
validation, the model's resize to its input size, the queue, the thread hop to the inference worker and
back, building the response and the transport. The server's own split comes from the same responses
(``preprocess_ms`` = validation + resize, ``queue_ms``, ``total_ms``); the pieces it cannot report are timed
here in-process on the same payload with the server's own functions: ``validate_step`` (decode + checks),
``preprocess_frames`` (the resize), the ``Batcher`` thread hop (a no-op call round trip) and
``PolicyServicer._response`` (building the response).

Two floors run in the same run, on the same payload, interleaved round by round with the service:

- openpi's websocket policy server (``openpi_server.WebsocketPolicyServer``, msgpack-numpy) serving a policy
  that does no work and answers a zero 16 x 7 chunk, driven by openpi's ``WebsocketClientPolicy``. openpi
  pins numpy 1.x, so it runs from its own interpreter: ``--openpi-python`` (a venv with
  ``pip install openpi-client openpi-server typing_extensions``: openpi-client 0.1.2 imports typing_extensions
  without declaring it); without it that column is skipped;
- a bare ``grpc.aio`` server (no protobuf parsing, no work) answering each request with as many bytes as the
  service's response to it (measured first), over a bidi stream and a unary method.

and the same with the same work as the model (``--work-ms``, default the service's median model time, measured
first): openpi's policy and the bare server's handler (awaiting a one-thread executor, as the service's
inference worker) run a busy numpy loop that long, and their overhead is the round trip minus the work they
report (openpi's ``server_timing.infer_ms``). That is **gRPC's floor** for this work: the same payload, the same
client (``--loop``: uvloop by default, as ``atlasvla serve`` runs; the bare server too), the same hop to a worker
thread, a reply of the service's size. A process that computes for tens of milliseconds answers its next message
from cold caches and sleeping threads, which costs every floor about a millisecond more than back-to-back no-work
calls do, so "same work" is the like-for-like floor of a model-serving round trip.

Earlier versions echoed the whole request back (150 KB for a raw frame, where the service answers ~0.5 KB) on
plain asyncio: ``--factors`` measures those choices side by side (reply size x event loop, work on a thread) so the
two floors can be told apart, and two more ways to hand the work over: the service's own (a SimpleQueue to a thread
and ``call_soon_threadsafe`` back, instead of ``run_in_executor``) and the synchronous grpc server (the work on its
handler thread, no hop).

``--client-resize`` adds a third payload, ``jpeg_model``: the JPEG a ``PolicyClient(resize_to_model=True)`` sends,
the frame brought to the model's input size on the client (``atlasvla_client.frames``), its episode started with
the intrinsics of that size; the server then decodes the small frame and resizes nothing.

Target (issue 35): service overhead p50 <= 1.25 x gRPC's floor, raw and JPEG, stream and unary. Prints a table and
a JSON document (also written to ``--json``).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path
from typing import Any, Optional

import numpy as np

from atlasvla.training.demo import start_server, stop_server
from atlasvla_client._proto import policy_pb2 as pb
from atlasvla_client._proto import policy_pb2_grpc as pbg
from atlasvla_client.frames import resize_rgb
from atlasvla_client.images import decode_image, encode_image, jpeg_size

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import SIZE, ee_pose, emit_json, start_request, summary, synthetic_frames  # noqa: E402

ECHO_METHOD = "/bench.Echo/Stream"
UNARY_METHOD = "/bench.Echo/Unary"
#: --factors: the floor's choices side by side, (name, reply: "echo" = the request back | "service" = the
#: service's response size, event loop of the bare server and the client, server: "aio" = grpc.aio awaiting
#: run_in_executor | "aio-queue" = grpc.aio handing the work to its own thread by a SimpleQueue and back by
#: call_soon_threadsafe, the service's own hand-off | "sync" = the synchronous grpc server, the work on its
#: handler thread (no hop at all))
FACTORS = (("echo_asyncio", "echo", "asyncio", "aio"), ("echo_uvloop", "echo", "uvloop", "aio"),
           ("small_asyncio", "service", "asyncio", "aio"), ("small_uvloop", "service", "uvloop", "aio"),
           ("small_uvloop_queue", "service", "uvloop", "aio-queue"),
           ("small_sync", "service", "uvloop", "sync"))  # fmt: skip

# The openpi side, run by --openpi-python: a no-work policy behind openpi's own server class (only `run` is
# overridden, to bind port 0 and print the port), and openpi's own client timing `infer` round trips.
OPENPI_SERVER = r"""
import asyncio, sys, time
import numpy as np
import websockets.asyncio.server as _server
from openpi_server.websocket_policy_server import WebsocketPolicyServer, _health_check

WORK_S = float(sys.argv[1]) / 1000 if len(sys.argv) > 1 else 0.0
A = np.random.default_rng(0).standard_normal((256, 256)).astype(np.float32)

class NoWork:  # no work, or (argv[1] ms) a busy numpy loop that long, like a model's compute
    def infer(self, obs):
        t0 = time.perf_counter()
        while time.perf_counter() - t0 < WORK_S:
            A @ A
        return {"actions": np.zeros((16, 7), np.float32)}
    def reset(self):
        pass

class Server(WebsocketPolicyServer):
    async def run(self):
        async with _server.serve(self._handler, "127.0.0.1", 0, compression=None, max_size=None,
                                 process_request=_health_check) as server:
            print(server.sockets[0].getsockname()[1], flush=True)
            await server.serve_forever()

Server(NoWork(), host="127.0.0.1", port=0).serve_forever()
"""

OPENPI_CLIENT = r"""
import json, sys, time
import numpy as np
from openpi_client.websocket_client_policy import WebsocketClientPolicy
port, kind, path, n = int(sys.argv[1]), sys.argv[2], sys.argv[3], int(sys.argv[4])
data = open(path, "rb").read()
image = np.frombuffer(data, np.uint8).reshape(224, 224, 3) if kind == "raw" else data
obs = {"observation/wrist_image": image, "observation/state": np.zeros(8, np.float32),
       "prompt": "put the red cube in the bowl"}
client = WebsocketClientPolicy(host="127.0.0.1", port=port)
for _ in range(5):
    client.infer(obs)
out = []
for _ in range(n):
    t0 = time.perf_counter()
    r = client.infer(obs)
    rtt = (time.perf_counter() - t0) * 1e3
    out.append(rtt - r["server_timing"]["infer_ms"])  # the server's own policy time is not overhead
print(json.dumps(out))
"""


# --- payloads ---------------------------------------------------------------------------------------


def payloads(quality: int, model_size: Optional[int] = None) -> dict[str, pb.Image]:
    """The frame as raw and JPEG; with ``model_size`` also ``jpeg_model``: the JPEG a ``resize_to_model`` client
    sends (the frame brought to the model's input size first, atlasvla_client.frames)."""
    frame = synthetic_frames(1)[0]
    out = {"raw": encode_image(frame, "raw"), "jpeg": encode_image(frame, "jpeg", quality=quality)}
    if model_size is not None:
        out["jpeg_model"] = encode_image(resize_rgb(frame, model_size), "jpeg", quality=quality)
    return out


def side_of(img: pb.Image) -> int:
    """The frame's side in pixels (the payloads are square)."""
    return int(img.raw.shape[0]) if img.WhichOneof("data") == "raw" else jpeg_size(img.jpeg, "jpeg")[0]


def start_for(seed: int, img: pb.Image) -> pb.StartEpisodeRequest:
    """The benchmarks' episode start, its camera scaled to the frame's side as a resizing client scales it."""
    side = side_of(img)
    return start_request(seed, size=side, focal_px=200.0 * side / SIZE)


def image_bytes(img: pb.Image) -> bytes:
    return img.raw.data if img.WhichOneof("data") == "raw" else img.jpeg


def step_request(img: pb.Image, episode_id: str, i: int) -> pb.StepRequest:
    r = pb.StepRequest(episode_id=episode_id, step_index=i)
    r.wrist_rgb.CopyFrom(img)
    r.proprio.ee_pose.values.extend(ee_pose(i).reshape(-1).tolist())
    r.proprio.gripper = 0.0
    return r


# --- the service --------------------------------------------------------------------------------------


async def service_round(target: str, img: pb.Image, n: int, seed: int, unary: bool = False) -> list[tuple[float, ...]]:
    """One episode of ``n`` full steps on one stream (or ``unary`` Step calls): (round trip, model, preprocess,
    queue, total, response bytes) each, times in ms."""
    import grpc

    rows = []
    async with grpc.aio.insecure_channel(target) as ch:
        stub = pbg.PolicyServiceStub(ch)
        eid = (await stub.StartEpisode(start_for(seed, img))).episode_id
        reqs = [step_request(img, eid, i) for i in range(n)]
        call = None if unary else stub.StreamSteps()
        for req in reqs:
            t0 = time.perf_counter()
            if call is None:
                resp = await stub.Step(req)
            else:
                await call.write(req)
                resp = await call.read()
            rtt = (time.perf_counter() - t0) * 1e3
            t = resp.timing
            rows.append((rtt, t.model_ms, t.preprocess_ms, t.queue_ms, t.total_ms, float(resp.ByteSize())))
        if call is not None:
            await call.done_writing()
            while await call.read() is not grpc.aio.EOF:
                pass
        await stub.EndEpisode(pb.EndEpisodeRequest(episode_id=eid))
    return rows


def run_loop(loop: str, coro: Any) -> Any:
    """``coro`` on a fresh event loop: uvloop's (as ``atlasvla serve`` runs) or asyncio's own."""
    if loop == "uvloop":
        import uvloop

        return uvloop.run(coro)
    return asyncio.run(coro)


# --- the bare grpc.aio echo ------------------------------------------------------------------------------


def busy(seconds: float) -> float:
    """A busy numpy loop of ``seconds`` (a model's compute: it takes the core and the caches); its duration."""
    a = np.random.default_rng(0).standard_normal((256, 256)).astype(np.float32)
    t0 = time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        a @ a
    return time.perf_counter() - t0


def _reply(msg: bytes, took: float, reply_bytes: int) -> bytes:
    head = np.float64(took).tobytes()
    return head + (msg if reply_bytes < 0 else bytes(max(0, reply_bytes - len(head))))


def run_echo_server(work_ms: float, reply_bytes: int, loop: str, server: str = "aio") -> None:
    """``--echo-server W``: a bare grpc.aio server (on ``loop``) with a bidi method and a unary one that answer
    each request with ``reply_bytes`` bytes (-1: the request's own bytes back); with W > 0 the handler first
    awaits W ms of busy work on one worker thread (the service's hop to its inference worker): by
    ``run_in_executor`` (``server`` "aio") or, as the service's batcher does, a SimpleQueue to a thread of its own
    and ``call_soon_threadsafe`` back ("aio-queue"). ``server`` "sync": the synchronous grpc server instead, the
    work done on its handler thread. The reply starts with the work's duration (float64 seconds)."""
    import concurrent.futures
    import queue
    import threading

    import grpc

    if server == "sync":
        return _run_sync_echo_server(work_ms, reply_bytes)
    pool = concurrent.futures.ThreadPoolExecutor(1)
    jobs: queue.SimpleQueue[tuple[asyncio.AbstractEventLoop, asyncio.Future[float]]] = queue.SimpleQueue()

    def worker() -> None:
        while True:
            lp, fut = jobs.get()
            lp.call_soon_threadsafe(fut.set_result, busy(work_ms / 1000))

    if server == "aio-queue":
        threading.Thread(target=worker, daemon=True).start()

    async def answer(msg: bytes) -> bytes:
        took = 0.0
        if work_ms > 0 and server == "aio-queue":
            lp = asyncio.get_running_loop()
            fut: asyncio.Future[float] = lp.create_future()
            jobs.put((lp, fut))
            took = await fut
        elif work_ms > 0:
            took = await asyncio.get_running_loop().run_in_executor(pool, busy, work_ms / 1000)
        return _reply(msg, took, reply_bytes)

    async def stream(request_iterator: Any, context: Any) -> Any:
        async for msg in request_iterator:
            yield await answer(msg)

    async def unary(msg: bytes, context: Any) -> bytes:
        return await answer(msg)

    async def main() -> None:
        server = grpc.aio.server(options=[("grpc.max_receive_message_length", 64 << 20)])
        handler = grpc.method_handlers_generic_handler(
            "bench.Echo",
            {
                "Stream": grpc.stream_stream_rpc_method_handler(stream),
                "Unary": grpc.unary_unary_rpc_method_handler(unary),
            },
        )
        server.add_generic_rpc_handlers((handler,))
        port = server.add_insecure_port("127.0.0.1:0")
        await server.start()
        print(port, flush=True)
        await server.wait_for_termination()

    run_loop(loop, main())


def _run_sync_echo_server(work_ms: float, reply_bytes: int) -> None:
    """The synchronous grpc server's floor: the same methods, the work on the handler's own thread."""
    import concurrent.futures

    import grpc

    def answer(msg: bytes) -> bytes:
        return _reply(msg, busy(work_ms / 1000) if work_ms > 0 else 0.0, reply_bytes)

    def stream(request_iterator: Any, context: Any) -> Any:
        for msg in request_iterator:
            yield answer(msg)

    def unary(msg: bytes, context: Any) -> bytes:
        return answer(msg)

    server = grpc.server(
        concurrent.futures.ThreadPoolExecutor(4), options=[("grpc.max_receive_message_length", 64 << 20)]
    )
    handler = grpc.method_handlers_generic_handler(
        "bench.Echo",
        {"Stream": grpc.stream_stream_rpc_method_handler(stream), "Unary": grpc.unary_unary_rpc_method_handler(unary)},
    )
    server.add_generic_rpc_handlers((handler,))
    port = server.add_insecure_port("127.0.0.1:0")
    server.start()
    print(port, flush=True)
    server.wait_for_termination()


async def echo_round(target: str, data: bytes, n: int, with_work: bool = False, unary: bool = False) -> list[float]:
    """Round trips in ms (minus the server's reported work with ``with_work``), on a stream or ``unary``."""
    import grpc

    out = []
    async with grpc.aio.insecure_channel(target, options=[("grpc.max_receive_message_length", 64 << 20)]) as ch:
        call = None if unary else ch.stream_stream(ECHO_METHOD)()
        once = ch.unary_unary(UNARY_METHOD)
        for _ in range(n):
            t0 = time.perf_counter()
            if call is None:
                reply = await once(data)
            else:
                await call.write(data)
                reply = await call.read()
            rtt = (time.perf_counter() - t0) * 1e3
            out.append(rtt - float(np.frombuffer(reply[:8], np.float64)[0]) * 1e3 if with_work else rtt)
        if call is not None:
            await call.done_writing()
    return out


def spawn_port_printer(cmd: list[str]) -> tuple[subprocess.Popen[str], int]:
    return port_of(subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True))


def port_of(proc: subprocess.Popen[str]) -> tuple[subprocess.Popen[str], int]:
    """``proc`` and the port it prints first (started beforehand: several start at once)."""
    assert proc.stdout is not None
    line = proc.stdout.readline()
    if not line.strip().isdigit():
        proc.kill()
        raise RuntimeError(f"{proc.args!r} did not print its port (got {line!r})")
    return proc, int(line)


# --- in-process split ----------------------------------------------------------------------------------


def inprocess_split(imgs: dict[str, pb.Image], reps: int) -> dict[str, dict[str, float]]:
    """p50 ms of the server-side pieces, with the server's own functions on the same payloads."""
    from atlasvla.model.policy import AtlasPolicy, EpisodeSpec
    from atlasvla.model.preprocess import preprocess_frames
    from atlasvla.server.batcher import Batcher, InferenceResult
    from atlasvla.server.episode_store import LiveEpisode
    from atlasvla.server.servicer import PolicyServicer, ServedModel
    from atlasvla.server.settings import ServerSettings
    from atlasvla.server.validation import validate_step

    policy = AtlasPolicy.default()
    S = policy.config.image_size
    model = ServedModel.describe(policy, ServerSettings())
    out: dict[str, dict[str, float]] = {}
    for kind, img in imgs.items():
        i, side = start_for(0, img).intrinsics, side_of(img)
        spec = EpisodeSpec("put the red cube in the bowl", i.fx, i.fy, i.cx, i.cy, side, side, np.eye(4), 0)
        state = policy.new_state([spec])
        req = step_request(img, "ep", 1)
        val, res = [], []
        obs = validate_step(req, spec)
        K = state.K[0].numpy()
        for _ in range(reps):
            t0 = time.perf_counter()
            obs = validate_step(req, spec)
            t1 = time.perf_counter()
            preprocess_frames(obs.rgb[None], None, K, S)
            t2 = time.perf_counter()
            val.append((t1 - t0) * 1e3)
            res.append((t2 - t1) * 1e3)
        out[kind] = dict(validate_decode_ms=summary(val)["p50_ms"], resize_ms=summary(res)["p50_ms"])
    # building a full response (16 actions) from a InferenceResult
    sr = InferenceResult(
        actions=np.zeros((policy.config.chunk_len, policy.config.action_dim), np.float32),
        state=state,
        world_tokens=1,
        world_anchored=1,
        ego_entries=1,
        queue_s=0.0,
        model_s=0.01,
        model_preprocess_ms=0.1,
        batch_size=1,
    )
    ep = LiveEpisode(
        episode_id="ep", owner="x", robot_id="x", spec=spec, state=state, created=0.0, last_seen=0.0, world_capacity=1
    )
    build = []
    for _ in range(reps):
        t0 = time.perf_counter()
        PolicyServicer._response(model, ep, 1, sr, t0, t0)
        build.append((time.perf_counter() - t0) * 1e3)

    # the worker thread hop: a no-op Batcher.call from the event loop and back
    async def hop() -> list[float]:
        b = Batcher(lambda: policy, threads=1)
        b.start()
        await b.wait_loaded()
        ts = []
        for _ in range(reps):
            t0 = time.perf_counter()
            await b.call(lambda p: None)
            ts.append((time.perf_counter() - t0) * 1e3)
        b.stop()
        return ts

    hops = asyncio.run(hop())
    out["common"] = dict(response_build_ms=summary(build)["p50_ms"], thread_hop_round_trip_ms=summary(hops)["p50_ms"])
    return out


# --- main ---------------------------------------------------------------------------------------------


def main(argv: Optional[list[str]] = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--steps", type=int, default=200, help="measured steps per payload, transport and system")
    ap.add_argument("--rounds", type=int, default=4, help="the steps are split into this many interleaved rounds")
    ap.add_argument("--warmup", type=int, default=5, help="unmeasured steps at the start of each round")
    ap.add_argument("--jpeg-quality", type=int, default=90)
    ap.add_argument("--threads", type=int, default=1, help="server torch / ORT threads")
    ap.add_argument("--onnx-dir", default=None, help="serve with ONNX Runtime from this export (as make serve)")
    ap.add_argument("--precision", default=None, help="the served precision (make serve: int8 with --onnx-dir)")
    ap.add_argument("--transports", default="stream,unary", help="comma-separated: stream (StreamSteps), unary (Step)")
    ap.add_argument(
        "--loop", choices=("uvloop", "asyncio"), default="uvloop", help="the clients' and bare servers' loop"
    )
    ap.add_argument("--factors", action="store_true", help="also the floor's reply size x event loop, side by side")
    ap.add_argument(
        "--client-resize",
        action="store_true",
        help="also a JPEG payload at the model's input size, as a resize_to_model client sends it (jpeg_model)",
    )
    ap.add_argument("--openpi-python", default=os.environ.get("OPENPI_PYTHON"), help="interpreter with openpi")
    ap.add_argument("--checkpoint", default=None, help="checkpoint folder (default: the bundled one)")
    ap.add_argument("--json", default=None, help="also write the JSON result here")
    ap.add_argument(
        "--work-ms",
        type=float,
        default=None,
        help="busy work of the 'same work' floors (default: the service's median model time, measured first)",
    )
    ap.add_argument("--echo-server", type=float, default=None, help=argparse.SUPPRESS)
    ap.add_argument("--reply-bytes", type=int, default=-1, help=argparse.SUPPRESS)
    ap.add_argument("--echo-kind", default="aio", choices=("aio", "aio-queue", "sync"), help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.echo_server is not None:
        run_echo_server(args.echo_server, args.reply_bytes, args.loop, args.echo_kind)
        return 0
    transports = [t.strip() for t in args.transports.split(",") if t.strip()]
    if not transports or set(transports) - {"stream", "unary"}:
        ap.error(f"--transports: stream and/or unary, got {args.transports!r}")
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    # the floors' busy work runs on one core, as the model's (--threads 1): no BLAS threads spinning beside it
    for var in ("OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "OMP_NUM_THREADS"):
        os.environ.setdefault(var, str(args.threads))
    if args.checkpoint is None:
        from atlasvla.model.policy import DEFAULT_CHECKPOINT

        args.checkpoint = str(DEFAULT_CHECKPOINT)
    model_size = None
    if args.client_resize:
        from atlasvla.model.checkpoint import read_config

        model_size = read_config(args.checkpoint)[0].image_size
    imgs = payloads(args.jpeg_quality, model_size)
    for img in imgs.values():  # the payloads decode as the server will decode them
        decode_image(img, expected_hw=(side_of(img), side_of(img)))
    per_round = max(1, args.steps // args.rounds)
    result: dict[str, Any] = dict(
        benchmark="bench_overhead",
        frame=f"{SIZE}x{SIZE}",
        payload_bytes={k: len(image_bytes(v)) for k, v in imgs.items()},
        steps=per_round * args.rounds,
        threads=args.threads,
        loop=args.loop,
        runtime="onnx" if args.onnx_dir else "torch",
        precision=args.precision,
        cpu_count=os.cpu_count(),
        python=platform.python_version(),
        load_avg_start=list(os.getloadavg()),
    )
    serve = ["--threads", str(args.threads), "--log-level", "WARNING", "--drain-grace-s", "2"]
    if args.onnx_dir:
        serve += ["--runtime", "onnx", "--onnx-dir", args.onnx_dir]
    if args.precision:
        serve += ["--precision", args.precision]
    srv, target = start_server(args.checkpoint, 600, serve_args=serve, stderr=subprocess.DEVNULL)
    warm = run_loop(args.loop, service_round(target, imgs["raw"], 30, seed=99))
    if args.work_ms is None:  # the floors' work: what the model takes on this machine now
        args.work_ms = float(np.median([r[1] for r in warm[5:]]))
    reply = int(np.median([r[5] for r in warm[5:]]))  # the service's response size: the floors answer as much
    result["work_ms"], result["reply_bytes"] = args.work_ms, reply
    me = [sys.executable, os.path.abspath(__file__), "--echo-server"]

    def bare(work: float, reply_bytes: int, loop: str, kind: str = "aio") -> subprocess.Popen[str]:
        cmd = [*me, str(work), "--reply-bytes", str(reply_bytes), "--loop", loop, "--echo-kind", kind]
        return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)

    started = {"no_work": bare(0, reply, args.loop), "same_work": bare(args.work_ms, reply, args.loop)}
    if args.factors:
        for name, kind, loop, server in FACTORS:
            started[f"factor_{name}"] = bare(args.work_ms, -1 if kind == "echo" else reply, loop, server)
    servers = {name: port_of(proc) for name, proc in started.items()}  # they start side by side
    openpi: Optional[subprocess.Popen[str]] = None
    openpi_w: Optional[subprocess.Popen[str]] = None
    openpi_port = openpi_w_port = 0
    files: dict[str, str] = {}
    if args.openpi_python:
        openpi, openpi_port = spawn_port_printer([args.openpi_python, "-c", OPENPI_SERVER])
        openpi_w, openpi_w_port = spawn_port_printer([args.openpi_python, "-c", OPENPI_SERVER, str(args.work_ms)])
        import tempfile

        tmp = tempfile.mkdtemp(prefix="bench_overhead_")
        for k, v in imgs.items():
            files[k] = os.path.join(tmp, f"{k}.bin")
            Path(files[k]).write_bytes(image_bytes(v))
    cells = [(k, t) for k in imgs for t in transports]
    service: dict[tuple[str, str], list[tuple[float, ...]]] = {c: [] for c in cells}
    floors: dict[tuple[str, str], dict[str, list[float]]] = {c: {n: [] for n in servers} for c in cells}
    openpi_rtt: dict[str, list[float]] = {k: [] for k in imgs}
    openpi_w_rtt: dict[str, list[float]] = {k: [] for k in imgs}
    try:
        for r in range(args.rounds):
            for kind, img in imgs.items():
                data = step_request(img, "e", 0).SerializeToString()
                for tr in transports:
                    print(f"round {r + 1}/{args.rounds} {kind} {tr} ...", file=sys.stderr, flush=True)
                    rows = run_loop(args.loop, service_round(target, img, per_round + args.warmup, r, tr == "unary"))
                    service[(kind, tr)] += rows[args.warmup :]
                    for name, (_, port) in servers.items():
                        if name.startswith("factor_") and tr == "unary":
                            continue
                        loop = next((lp for n, _, lp, _ in FACTORS if name == f"factor_{n}"), args.loop)
                        got = run_loop(
                            loop,
                            echo_round(
                                f"127.0.0.1:{port}", data, per_round + args.warmup, name != "no_work", tr == "unary"
                            ),
                        )
                        floors[(kind, tr)][name] += got[args.warmup :]
                if openpi is not None:
                    for port, into in ((openpi_port, openpi_rtt), (openpi_w_port, openpi_w_rtt)):
                        cmd = [args.openpi_python, "-c", OPENPI_CLIENT, str(port), kind, files[kind], str(per_round)]
                        done = subprocess.run(cmd, capture_output=True, text=True)
                        if done.returncode != 0:  # e.g. a package missing from that venv: say which
                            why = done.stderr[-2000:]
                            raise SystemExit(f"the openpi client in {args.openpi_python} failed:\n{why}")
                        into[kind] += json.loads(done.stdout)
    finally:
        stop_server(srv)
        for p in [proc for proc, _ in servers.values()] + [openpi, openpi_w]:
            if p is not None:
                p.terminate()
                p.wait(10)
    print("in-process split ...", file=sys.stderr, flush=True)
    split = inprocess_split(imgs, reps=200)
    result["in_process_split_p50_ms"] = split
    table: dict[str, dict[str, Any]] = {}
    for kind, tr in cells:
        a = np.asarray(service[(kind, tr)])
        rtt, model, pre, queue, total = a.T[:5]
        overhead = rtt - model
        row: dict[str, Any] = dict(
            round_trip=summary(rtt),
            model=summary(model),
            overhead=summary(overhead),
            server_preprocess=summary(pre),
            server_queue=summary(queue),
            server_total=summary(total),
            server_total_minus_model=summary(total - model),
            round_trip_minus_server_total=summary(rtt - total),
            server_after_model=summary(total - model - pre - queue),  # hop back + response build
            grpc_no_work_round_trip=summary(floors[(kind, tr)]["no_work"]),
            grpc_floor=summary(floors[(kind, tr)]["same_work"]),
        )
        for name, *_ in FACTORS:
            if floors[(kind, tr)].get(f"factor_{name}"):
                row[f"floor_factor_{name}"] = summary(floors[(kind, tr)][f"factor_{name}"])
        row["overhead_over_grpc_floor_p50"] = row["overhead"]["p50_ms"] / row["grpc_floor"]["p50_ms"]
        row["target_overhead_le_1_25_floor"] = bool(row["overhead_over_grpc_floor_p50"] <= 1.25)
        if openpi is not None:
            row["openpi_no_work_round_trip"] = summary(openpi_rtt[kind])
            row["openpi_same_work_overhead"] = summary(openpi_w_rtt[kind])
        table[f"{kind}/{tr}"] = row
    result["results"] = table
    result["load_avg_end"] = list(os.getloadavg())

    print()
    print(
        f"AtlasVLA serving overhead: {SIZE}x{SIZE} frames (raw {result['payload_bytes']['raw']} B, JPEG q"
        f"{args.jpeg_quality} {result['payload_bytes']['jpeg']} B"
        + (f", jpeg_model {model_size}x{model_size} {result['payload_bytes']['jpeg_model']} B" if model_size else "")
        + f"), {result['runtime']} runtime, loopback, "
        f"{args.loop} clients, {result['steps']} steps each, {os.cpu_count()} CPUs; reply {reply} B, work "
        f"{args.work_ms:.1f} ms; p50 / p99 ms"
    )
    keys = [
        ("round_trip", "service round trip"),
        ("model", "  model (reported)"),
        ("overhead", "service overhead (rtt - model)"),
        ("server_preprocess", "  server: validation + resize"),
        ("server_queue", "  server: queue + hop in"),
        ("server_after_model", "  server: hop back + response"),
        ("round_trip_minus_server_total", "  transport (rtt - server total)"),
        ("grpc_no_work_round_trip", "bare grpc.aio, no work"),
        ("grpc_floor", "gRPC floor: same work on a thread"),
        *((f"floor_factor_{n}", f"  floor, reply {k}, {lp}, {sv}") for n, k, lp, sv in FACTORS),
        ("openpi_no_work_round_trip", "openpi websocket, no work"),
        ("openpi_same_work_overhead", "openpi, same work: rtt - infer"),
    ]
    cols = list(table)
    w = max(len(label) for _, label in keys) + 2
    print(f"{'':<{w}}" + "".join(f"{c:>18}" for c in cols))
    for key, label in keys:
        have = [c for c in cols if key in table[c]]
        if not have:
            continue
        row_cells = "".join(
            f"{table[c][key]['p50_ms']:>9.2f} /{table[c][key]['p99_ms']:>7.2f}" if key in table[c] else f"{'-':>18}"
            for c in cols
        )
        print(f"{label:<{w}}{row_cells}")
    print(
        f"{'overhead / gRPC floor (p50)':<{w}}"
        + "".join(f"{table[c]['overhead_over_grpc_floor_p50']:>17.2f}x" for c in cols)
        + "   target <= 1.25"
    )
    c = split["common"]
    print(
        "in-process p50: "
        + ", ".join(
            f"{k}: validate+decode {v['validate_decode_ms']:.3f}, resize {v['resize_ms']:.3f}"
            for k, v in split.items()
            if k != "common"
        )
        + f"; response build {c['response_build_ms']:.3f}; worker hop round trip {c['thread_hop_round_trip_ms']:.3f} ms"
    )
    print()
    emit_json(result, args.json)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
