"""Request builders and small helpers shared by the service tests (raw gRPC stubs, no client library)."""

from __future__ import annotations

import contextlib
import math
import os
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any, Iterable, Iterator, Mapping, Optional

import grpc
import numpy as np

from atlasvla.server.settings import ServerSettings
from atlasvla_client._proto import policy_pb2 as pb
from atlasvla_client._proto import policy_pb2_grpc as pbg
from atlasvla_client.images import encode_image
from atlasvla_client.tensors import numpy_to_tensor

H, W = 48, 64  # frames sent by the tests (the model resizes to its own input size)
IDENTITY16 = np.eye(4).reshape(-1).tolist()


def make_settings(**overrides: Any) -> ServerSettings:
    """Settings for a test server: loopback, a free port, metrics off, batching on."""
    values: dict[str, Any] = dict(
        host="127.0.0.1", port=0, metrics_port=-1, threads=2, max_batch=8, max_batch_wait_ms=10.0, drain_grace_s=2.0
    )
    values.update(overrides)
    return ServerSettings(**values)


def stub_for(target: str, credentials: Optional[grpc.ChannelCredentials] = None, **channel_kw):
    opts = [("grpc.max_send_message_length", 64 * 1024 * 1024), ("grpc.max_receive_message_length", 64 * 1024 * 1024)]
    if credentials is None:
        ch = grpc.insecure_channel(target, options=opts)
    else:
        ch = grpc.secure_channel(target, credentials, options=opts + list(channel_kw.get("options", [])))
    return pbg.PolicyServiceStub(ch), ch


def start_request(
    seed: int = 0, instruction: str = "put the red cube in the bowl", robot_id: str = ""
) -> pb.StartEpisodeRequest:
    h2c = np.eye(4)
    h2c[:3, 3] = [0.0, 0.05, 0.04]
    return pb.StartEpisodeRequest(
        instruction=instruction,
        intrinsics=pb.Intrinsics(fx=60.0, fy=60.0, cx=W / 2, cy=H / 2, width=W, height=H),
        hand_to_camera=pb.Matrix4x4(values=h2c.reshape(-1).tolist()),
        robot_id=robot_id,
        seed=seed,
    )


def ee_pose(step: int) -> np.ndarray:
    a = 0.05 * step
    T = np.eye(4)
    T[:3, :3] = np.array([[math.cos(a), -math.sin(a), 0.0], [math.sin(a), math.cos(a), 0.0], [0.0, 0.0, 1.0]])
    T[:3, 3] = [0.4 + 0.01 * step, 0.0, 0.3]
    # point the camera down: rotate 180 deg about x
    Rx = np.diag([1.0, -1.0, -1.0, 1.0])
    return T @ Rx


def frame(seed: int, step: int) -> np.ndarray:
    rng = np.random.default_rng(seed * 10007 + step)
    base = rng.integers(0, 256, size=(H // 8, W // 8, 3), dtype=np.uint8)
    return np.kron(base, np.ones((8, 8, 1), dtype=np.uint8))  # blocky: compresses well, decodes exactly-ish


def depth_map(seed: int, step: int) -> np.ndarray:
    rng = np.random.default_rng(seed * 7919 + step)
    d = (0.3 + 0.4 * rng.random((H, W))).astype(np.float32)
    d[:2, :] = 0.0  # some missing readings
    return d


def step_request(
    episode_id: str, step: int, seed: int = 0, *, encoding: str = "jpeg", depth: bool = True, gripper: float = 0.0
) -> pb.StepRequest:
    req = pb.StepRequest(episode_id=episode_id, step_index=step, timestamp=1.7e9 + 0.1 * step)
    encode_image(frame(seed, step), encoding, out=req.wrist_rgb)
    if depth:
        numpy_to_tensor(depth_map(seed, step), out=req.depth)
    req.proprio.ee_pose.values.extend(ee_pose(step).reshape(-1).tolist())
    req.proprio.gripper = gripper
    req.proprio.joint_positions.extend([0.0, -0.5, 0.0, -2.0, 0.0, 1.5, 0.8])
    return req


def actions_of(resp: pb.StepResponse) -> np.ndarray:
    return np.array([list(a.values) for a in resp.actions], dtype=np.float32)


def run_unary(stub, seed: int, steps: int, instruction: str = "put the red cube in the bowl", metadata=None):
    start = stub.StartEpisode(start_request(seed, instruction), metadata=metadata)
    eid = start.episode_id
    responses = [stub.Step(step_request(eid, i, seed), metadata=metadata) for i in range(steps)]
    return eid, responses


def run_stream(stub, seed: int, steps: int, instruction: str = "put the red cube in the bowl", metadata=None):
    start = stub.StartEpisode(start_request(seed, instruction), metadata=metadata)
    eid = start.episode_id
    responses = list(stub.StreamSteps(iter([step_request(eid, i, seed) for i in range(steps)]), metadata=metadata))
    return eid, responses


def rpc_error(fn, *args, **kw) -> grpc.RpcError:
    try:
        fn(*args, **kw)
    except grpc.RpcError as exc:
        return exc
    raise AssertionError("expected the call to fail")


def metric_samples(text: str) -> dict:
    """{(sample name, frozenset(labels)): value} from a /metrics page, parsed with prometheus_client's parser."""
    from prometheus_client.parser import text_string_to_metric_families

    out = {}
    for fam in text_string_to_metric_families(text):
        for s in fam.samples:
            out[(s.name, frozenset(s.labels.items()))] = s.value
    return out


def families(text: str) -> dict:
    from prometheus_client.parser import text_string_to_metric_families

    return {fam.name: fam for fam in text_string_to_metric_families(text)}


def chunks(it: Iterable, n: int):
    buf = []
    for x in it:
        buf.append(x)
        if len(buf) == n:
            yield buf
            buf = []
    if buf:
        yield buf


@contextlib.contextmanager
def gated_policy_step(policy: Any) -> Iterator[threading.Event]:
    """Holds every ``policy.observe`` call (the real model, once released) until the block ends.

    Yields the event set when a step has entered the model; at exit the held steps run and ``policy.observe`` is the
    class's again.
    """
    entered, release = threading.Event(), threading.Event()
    real_step = policy.observe

    def gated_step(state, obs, sample=True):
        entered.set()
        release.wait(30)
        return real_step(state, obs, sample=sample)

    policy.observe = gated_step
    try:
        yield entered
    finally:
        release.set()
        del policy.observe


@contextlib.contextmanager
def noticed_policy_step(policy: Any) -> Iterator[threading.Event]:
    """Yields an event set whenever ``policy.observe`` (the real one, run as it is) is entered; at exit
    ``policy.observe`` is the class's again."""
    entered = threading.Event()
    real_step = policy.observe

    def noticed_step(state, obs, sample=True):
        entered.set()
        return real_step(state, obs, sample=sample)

    policy.observe = noticed_step
    try:
        yield entered
    finally:
        del policy.observe


TINY_SERVE_ARGS = ("--preset", "tiny", "--port", "0", "--metrics-port", "-1")


def serve_command(*args: str) -> list[str]:
    """``atlasvla serve ARGS`` run by this interpreter."""
    return [sys.executable, "-m", "atlasvla.cli", "serve", *args]


def read_until(proc: subprocess.Popen[str], needle: str, timeout: float, seen: list[str]) -> str:
    """Reads ``proc``'s stdout line by line (appending to ``seen``) until a line contains ``needle``; that line."""
    assert proc.stdout is not None  # stdout=PIPE
    deadline = time.time() + timeout
    while time.time() < deadline:
        line = proc.stdout.readline()
        if not line:
            if proc.poll() is not None:
                break
            continue
        seen.append(line)
        if needle in line:
            return line
    raise AssertionError(f"never saw {needle!r}; stdout so far: {''.join(seen)}")


@contextlib.contextmanager
def serve_subprocess(
    *args: str, stderr_path: Path, env: Optional[Mapping[str, str]] = None
) -> Iterator[tuple[subprocess.Popen[str], str]]:
    """``atlasvla serve`` (tiny preset, port 0, no metrics, then ``args``) in a subprocess, once it is ready.

    Yields (process, 'host:port'); stdout stays a pipe, INFO logs are appended to ``stderr_path``, ``env`` adds
    to the environment. A process still running at exit is killed.
    """
    with open(stderr_path, "a") as stderr:
        proc = subprocess.Popen(
            serve_command(*TINY_SERVE_ARGS, *args),
            stdout=subprocess.PIPE,
            stderr=stderr,
            text=True,
            env={**os.environ, "ATLASVLA_LOG_LEVEL": "INFO", **(env or {})},
        )
    try:
        seen: list[str] = []
        target = read_until(proc, "listening on", 60, seen).strip().rsplit(" ", 1)[-1]
        read_until(proc, "ready", 60, seen)
        yield proc, target
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
