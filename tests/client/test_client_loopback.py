"""Client-side transport behaviour against a tiny in-test gRPC server: bearer-token metadata,
retries with backoff only on UNAVAILABLE, deadlines, error mapping, stream sessions, memory-only
steps (observe), the async client and the same requests from the sync and async paths.

The fake servicer here only echoes deterministic responses; it says nothing about the real server's
semantics (those are tested against the real server elsewhere).
"""

from __future__ import annotations

import asyncio
import socket
import threading
import time
from concurrent import futures
from typing import Dict, Iterator, List

import grpc
import numpy as np
import pytest

from atlasvla_client._proto import policy_pb2, policy_pb2_grpc
from atlasvla_client.aio import AsyncPolicyClient
from atlasvla_client.client import PolicyClient
from atlasvla_client.errors import ContractError, PolicyError
from atlasvla_client.executor import ActionChunkExecutor
from atlasvla_client.images import decode_image
from atlasvla_client.requests import RequestBuilder, StepInput
from atlasvla_client.tensors import numpy_to_tensor, proto_to_matrix

TOKEN = "s3cret-token"
CHUNK = 16
SLOW_STEP = 99  # the fake sleeps before answering this step_index
BAD_STEP = 13  # the fake answers INVALID_ARGUMENT


class FakeServicer(policy_pb2_grpc.PolicyServiceServicer):
    """Deterministic echo servicer with failure injection."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.calls: Dict[str, int] = {}
        self.metadata: List[Dict[str, str]] = []
        self.unavailable: Dict[str, int] = {}  # method -> remaining injected UNAVAILABLE failures
        self.slow_s = 1.0
        self.last_step_request: policy_pb2.StepRequest = policy_pb2.StepRequest()
        self.step_requests: List[policy_pb2.StepRequest] = []

    def _enter(self, method: str, context: grpc.ServicerContext) -> None:
        with self.lock:
            self.calls[method] = self.calls.get(method, 0) + 1
            self.metadata.append(dict(context.invocation_metadata()))
            left = self.unavailable.get(method, 0)
            if left:
                self.unavailable[method] = left - 1
        if left:
            context.abort(grpc.StatusCode.UNAVAILABLE, f"injected outage ({left} left)")

    def _respond(self, req: policy_pb2.StepRequest, context: grpc.ServicerContext) -> policy_pb2.StepResponse:
        if req.step_index == BAD_STEP:
            context.abort(grpc.StatusCode.INVALID_ARGUMENT, "wrist_rgb.jpeg: undecodable JPEG bytes")
        if req.step_index == SLOW_STEP:
            time.sleep(self.slow_s)
        self.last_step_request = req
        self.step_requests.append(req)
        resp = policy_pb2.StepResponse(episode_id=req.episode_id, step_index=req.step_index)
        for i in range(0 if req.memory_only else CHUNK):  # memory-only steps are answered without actions
            s = req.step_index + i
            resp.actions.add(step_index=s, values=[0.001 * s, 0.0, 0.0, 0.0, 0.0, 0.0, float(s % 2)])
        resp.timing.total_ms = 1.5
        resp.timing.model_ms = 1.0
        resp.timing.batch_size = 1
        resp.memory.world_tokens = int(req.step_index) + 1
        resp.memory.world_capacity = 2048
        return resp

    def GetServerInfo(self, request, context):
        self._enter("GetServerInfo", context)
        return policy_pb2.ServerInfo(server_version="fake", chunk_length=CHUNK, image_encodings=["jpeg", "png", "raw"])

    def StartEpisode(self, request, context):
        self._enter("StartEpisode", context)
        proto_to_matrix(request.hand_to_camera, field="hand_to_camera", rigid=True)
        return policy_pb2.StartEpisodeResponse(episode_id=f"ep-{request.seed}", idle_timeout_s=60.0)

    def Step(self, request, context):
        self._enter("Step", context)
        return self._respond(request, context)

    def StreamSteps(self, request_iterator: Iterator[policy_pb2.StepRequest], context):
        self._enter("StreamSteps", context)
        for req in request_iterator:
            yield self._respond(req, context)

    def EndEpisode(self, request, context):
        self._enter("EndEpisode", context)
        resp = policy_pb2.EndEpisodeResponse(episode_id=request.episode_id, steps=3, duration_s=0.5)
        resp.latency.p50_ms = 1.5
        if request.HasField("success"):
            resp.success = request.success
        return resp

    def GetWorldState(self, request, context):
        self._enter("GetWorldState", context)
        m = 5
        ws = policy_pb2.WorldState(episode_id=request.episode_id, voxel_size=0.025, step_index=2, capacity=2048)
        numpy_to_tensor(np.arange(m * 3, dtype=np.float32).reshape(m, 3), out=ws.centers)
        numpy_to_tensor(np.ones(m, np.float32), out=ws.weights)
        numpy_to_tensor(np.arange(m, dtype=np.int64), out=ws.last_seen)
        numpy_to_tensor(np.array([1, 0, 0, 0, 0], np.uint8), out=ws.anchored)
        if request.episode_id == "bad-world":
            numpy_to_tensor(np.ones(m + 1, np.float32), out=ws.weights)
        return ws


@pytest.fixture()
def fake():
    servicer = FakeServicer()
    server = grpc.server(futures.ThreadPoolExecutor(max_workers=8))
    policy_pb2_grpc.add_PolicyServiceServicer_to_server(servicer, server)
    port = server.add_insecure_port("127.0.0.1:0")
    server.start()
    servicer.target = f"127.0.0.1:{port}"
    try:
        yield servicer
    finally:
        server.stop(grace=None)


def _client(fake: FakeServicer, **kw) -> PolicyClient:
    kw.setdefault("token", TOKEN)
    kw.setdefault("timeout_s", 5.0)
    kw.setdefault("backoff_initial_s", 0.01)
    kw.setdefault("backoff_max_s", 0.02)
    return PolicyClient(fake.target, **kw)


def _frame() -> np.ndarray:
    return np.random.default_rng(0).integers(0, 256, (32, 48, 3), dtype=np.uint8)


def _step_kwargs() -> dict:
    T = np.eye(4)
    T[:3, 3] = [0.4, 0.0, 0.3]
    return {"ee_pose": T, "gripper": 0.0}


def _free_port() -> int:
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


# ---- metadata, decoding ------------------------------------------------------------------


def test_bearer_token_sent_on_every_call(fake) -> None:
    with _client(fake) as c:
        c.server_info()
        ep = c.start_episode(
            "pick", {"fx": 40, "fy": 40, "cx": 24, "cy": 16, "width": 48, "height": 32}, np.eye(4), seed=7
        )
        assert ep.episode_id == "ep-7" and ep.idle_timeout_s == 60.0
        ep.step(0, _frame(), **_step_kwargs())
        with ep.stream() as s:
            s.step(1, _frame(), **_step_kwargs())
        ep.world_state()
        ep.end(success=True)
    assert len(fake.metadata) == 6
    for md in fake.metadata:
        assert md.get("authorization") == f"Bearer {TOKEN}"
        assert "atlasvla-client" in md.get("user-agent", "")


def test_no_token_no_authorization_header(fake) -> None:
    with _client(fake, token=None) as c:
        c.server_info()
    assert "authorization" not in fake.metadata[-1]


def test_step_request_and_result_decoding(fake) -> None:
    with _client(fake, image_encoding="png") as c:
        depth = np.full((32, 48), 0.75, np.float64)
        res = c.step("ep-1", 4, _frame(), depth=depth, joint_positions=[0.1] * 7, timestamp=123.5, **_step_kwargs())
    req = fake.last_step_request
    assert req.step_index == 4 and req.timestamp == 123.5 and list(req.proprio.joint_positions) == [0.1] * 7
    np.testing.assert_array_equal(decode_image(req.wrist_rgb, expected_hw=(32, 48)), _frame())
    assert req.depth.dtype == policy_pb2.DTYPE_FLOAT32  # float64 depth is sent as float32 metres
    assert res.actions.dtype == np.float32 and res.actions.shape == (CHUNK, 7)
    assert res.action_steps.dtype == np.int64 and res.action_steps.tolist() == list(range(4, 4 + CHUNK))
    assert res.actions[1, 6] == 1.0 and res.actions[1, 0] == pytest.approx(0.005)
    assert res.timing["total_ms"] == 1.5 and res.timing["batch_size"] == 1
    assert res.memory == {
        "world_tokens": 5,
        "world_capacity": 2048,
        "world_anchored": 0,
        "ego_entries": 0,
        "ego_capacity": 0,
    }
    assert res.replayed is False and res.round_trip_ms > 0
    ex = ActionChunkExecutor("open_loop", open_loop_steps=8, chunk_length=CHUNK)
    ex.add_step_result(res)
    assert ex.action_for(4)[0] == pytest.approx(0.004)


def test_client_side_validation_fails_fast(fake) -> None:
    with _client(fake) as c:
        bad = np.diag([1.0, 1.0, -1.0, 1.0])
        with pytest.raises(ContractError) as ei:
            c.step("ep", 0, _frame(), ee_pose=bad, gripper=0.0)
        assert ei.value.field == "proprio.ee_pose"
        with pytest.raises(ContractError) as ei:
            c.step("ep", 0, _frame(), ee_pose=np.eye(4), gripper=2.0)
        assert ei.value.field == "proprio.gripper"
        with pytest.raises(ContractError) as ei:
            c.start_episode("x", {"fx": 1, "fy": 1, "cx": 1, "cy": 1, "width": 2, "height": 2}, bad)
        assert ei.value.field == "hand_to_camera"
    assert fake.calls.get("Step", 0) == 0 and fake.calls.get("StartEpisode", 0) == 0


def test_end_episode_and_world_state(fake) -> None:
    with _client(fake) as c:
        s = c.end_episode("ep-1")
        assert s.success is None and s.steps == 3 and s.latency["p50_ms"] == 1.5
        assert c.end_episode("ep-1", success=False).success is False
        ws = c.world_state("ep-1")
        assert ws["centers"].shape == (5, 3) and ws["centers"].dtype == np.float32
        assert ws["last_seen"].dtype == np.int64 and ws["anchored"].tolist() == [1, 0, 0, 0, 0]
        assert ws["centroids"] is None and ws["voxel_size"] == 0.025
        with pytest.raises(ContractError) as ei:
            c.world_state("bad-world")
        assert ei.value.field == "weights"


# ---- retries -------------------------------------------------------------------------------


def test_unavailable_retried_until_success(fake) -> None:
    fake.unavailable["Step"] = 2
    with _client(fake, retries=3) as c:
        res = c.step("ep", 0, _frame(), **_step_kwargs())
    assert res.step_index == 0
    assert fake.calls["Step"] == 3
    assert all(md["authorization"] == f"Bearer {TOKEN}" for md in fake.metadata)


def test_unavailable_gives_up_after_retries(fake) -> None:
    fake.unavailable["GetServerInfo"] = 5
    with _client(fake, retries=1) as c:
        with pytest.raises(PolicyError) as ei:
            c.server_info()
    assert ei.value.code == grpc.StatusCode.UNAVAILABLE and "injected outage" in ei.value.details
    assert ei.value.method == "GetServerInfo"
    assert fake.calls["GetServerInfo"] == 2


def test_retries_zero_means_one_attempt(fake) -> None:
    fake.unavailable["GetServerInfo"] = 1
    with _client(fake, retries=0) as c:
        with pytest.raises(PolicyError):
            c.server_info()
        assert c.server_info().server_version == "fake"
    assert fake.calls["GetServerInfo"] == 2


def test_other_errors_are_not_retried(fake) -> None:
    with _client(fake, retries=3) as c:
        with pytest.raises(PolicyError) as ei:
            c.step("ep", BAD_STEP, _frame(), **_step_kwargs())
    assert ei.value.code == grpc.StatusCode.INVALID_ARGUMENT
    assert ei.value.details == "wrist_rgb.jpeg: undecodable JPEG bytes"
    assert isinstance(ei.value.__cause__, grpc.RpcError)
    assert fake.calls["Step"] == 1


def test_backoff_grows_and_is_capped() -> None:
    c = PolicyClient("127.0.0.1:1", backoff_initial_s=0.1, backoff_max_s=0.5)
    try:
        for attempt, hi in [(0, 0.1), (1, 0.2), (2, 0.4), (3, 0.5), (10, 0.5)]:
            b = c.retry.delay(attempt)
            assert hi * 0.5 <= b <= hi
    finally:
        c.close()


def test_server_down_is_unavailable_after_retries() -> None:
    c = PolicyClient(f"127.0.0.1:{_free_port()}", retries=2, timeout_s=2.0, backoff_initial_s=0.01, backoff_max_s=0.02)
    t0 = time.perf_counter()
    with pytest.raises(PolicyError) as ei:
        c.server_info()
    c.close()
    assert ei.value.code == grpc.StatusCode.UNAVAILABLE
    assert time.perf_counter() - t0 < 6.0


# ---- deadlines -------------------------------------------------------------------------------


def test_deadline_exceeded_not_retried(fake) -> None:
    fake.slow_s = 1.0
    with _client(fake, timeout_s=0.2, retries=3) as c:
        t0 = time.perf_counter()
        with pytest.raises(PolicyError) as ei:
            c.step("ep", SLOW_STEP, _frame(), **_step_kwargs())
        assert time.perf_counter() - t0 < 0.9
    assert ei.value.code == grpc.StatusCode.DEADLINE_EXCEEDED
    assert fake.calls["Step"] == 1


def test_every_unary_call_has_a_deadline(fake, monkeypatch) -> None:
    seen: List[object] = []
    with _client(fake, timeout_s=3.5) as c:
        for name in ("GetServerInfo", "StartEpisode", "Step", "EndEpisode", "GetWorldState"):
            real = getattr(c._stub, name)

            def wrapper(req, *, _real=real, **kw):
                seen.append(kw.get("timeout"))
                return _real(req, **kw)

            monkeypatch.setattr(c._stub, name, wrapper)
        ep = c.start_episode("x", {"fx": 40, "fy": 40, "cx": 24, "cy": 16, "width": 48, "height": 32}, np.eye(4))
        c.server_info()
        ep.step(0, _frame(), **_step_kwargs())
        ep.world_state()
        ep.end()
    assert seen == [3.5] * 5


# ---- streams ---------------------------------------------------------------------------------


def test_stream_in_order(fake) -> None:
    with _client(fake) as c, c.stream("ep-s") as s:
        for t in range(5):
            r = s.step(t, _frame(), **_step_kwargs())
            assert r.step_index == t and r.episode_id == "ep-s" and r.action_steps[0] == t
    assert fake.calls["StreamSteps"] == 1


def test_stream_error_then_reopen(fake) -> None:
    with _client(fake) as c, c.stream("ep-s") as s:
        s.step(0, _frame(), **_step_kwargs())
        with pytest.raises(PolicyError) as ei:
            s.step(BAD_STEP, _frame(), **_step_kwargs())
        assert ei.value.code == grpc.StatusCode.INVALID_ARGUMENT and "wrist_rgb.jpeg" in ei.value.details
        assert s.step(1, _frame(), **_step_kwargs()).step_index == 1  # a fresh stream
    assert fake.calls["StreamSteps"] == 2


def test_stream_unavailable_resends_on_new_stream(fake) -> None:
    fake.unavailable["StreamSteps"] = 2
    with _client(fake, retries=3) as c, c.stream("ep-s") as s:
        assert s.step(0, _frame(), **_step_kwargs()).step_index == 0
    assert fake.calls["StreamSteps"] == 3


def test_stream_per_step_deadline(fake) -> None:
    fake.slow_s = 1.0
    with _client(fake, timeout_s=0.25) as c:
        s = c.stream("ep-s")
        s.step(0, _frame(), **_step_kwargs())
        t0 = time.perf_counter()
        with pytest.raises(PolicyError) as ei:
            s.step(SLOW_STEP, _frame(), **_step_kwargs())
        assert ei.value.code == grpc.StatusCode.DEADLINE_EXCEEDED
        assert time.perf_counter() - t0 < 0.9
        s.close()
        with pytest.raises(PolicyError):
            s.step(1, _frame(), **_step_kwargs())  # closed session
        s.close()  # idempotent


# ---- memory-only steps (observe) -------------------------------------------------------------


def test_observe_sends_memory_only_and_gets_no_actions(fake) -> None:
    with _client(fake) as c:
        r = c.observe("ep-o", 0, _frame(), **_step_kwargs())
        assert fake.last_step_request.memory_only and r.step_index == 0
        assert r.actions.shape[0] == 0 and r.action_steps.shape == (0,)
        with c.stream("ep-o") as s:
            r = s.observe(StepInput(1, _frame(), **_step_kwargs()))
            assert fake.last_step_request.memory_only and r.actions.shape[0] == 0
            r = s.step(StepInput(2, _frame(), **_step_kwargs()))  # the next full step on the same stream
            assert not fake.last_step_request.memory_only
            assert r.actions.shape == (CHUNK, 7) and r.action_steps[0] == 2
        r = c.step("ep-o", 3, _frame(), **_step_kwargs())
        assert not fake.last_step_request.memory_only and r.actions.shape == (CHUNK, 7)
    assert fake.calls["StreamSteps"] == 1 and fake.calls["Step"] == 2


def test_async_observe_sends_memory_only(fake) -> None:
    async def main() -> None:
        async with AsyncPolicyClient(fake.target) as c:
            r = await c.observe("ep-o", StepInput(0, _frame(), **_step_kwargs()))
            assert fake.last_step_request.memory_only and r.actions.shape[0] == 0
            async with c.stream("ep-o") as s:
                r = await s.observe(1, _frame(), **_step_kwargs())
                assert fake.last_step_request.memory_only and r.actions.shape[0] == 0
                r = await s.step(2, _frame(), **_step_kwargs())
                assert not fake.last_step_request.memory_only and r.actions.shape == (CHUNK, 7)

    asyncio.run(main())


def test_sync_and_async_paths_send_the_same_request(fake) -> None:
    """Unary and stream, sync and async, StepInput and keyword form: one request, byte for byte."""
    depth = np.full((32, 48), 0.5, np.float32)
    fields = dict(depth=depth, joint_positions=[0.1, -0.2], timestamp=1.7e9, **_step_kwargs())
    inp = StepInput(5, _frame(), **fields)
    kw = dict(image_encoding="png", token=None)
    with _client(fake, **kw) as c:
        c.step("ep-same", inp)
        c.step("ep-same", 5, _frame(), **fields)
        with c.stream("ep-same") as s:
            s.step(inp)
            s.observe(inp)

    async def main() -> None:
        async with AsyncPolicyClient(fake.target, image_encoding="png") as c:
            await c.step("ep-same", inp)
            async with c.stream("ep-same") as s:
                await s.step(5, _frame(), **fields)
                await s.observe(inp)

    asyncio.run(main())
    sent = [r.SerializeToString(deterministic=True) for r in fake.step_requests]
    expected = RequestBuilder(image_encoding="png").step("ep-same", inp).SerializeToString(deterministic=True)
    memory_only = RequestBuilder(image_encoding="png").step("ep-same", inp, memory_only=True)
    assert len(sent) == 7
    full = [sent[i] for i in (0, 1, 2, 4, 5)]
    assert full == [expected] * 5
    assert sent[3] == sent[6] == memory_only.SerializeToString(deterministic=True)


# ---- async client ----------------------------------------------------------------------------


def test_async_client(fake) -> None:
    fake.unavailable["Step"] = 1

    async def main() -> None:
        async with AsyncPolicyClient(fake.target, token=TOKEN, timeout_s=5.0, backoff_initial_s=0.01) as c:
            info = await c.server_info()
            assert info.chunk_length == CHUNK
            ep = await c.start_episode(
                "x", {"fx": 40, "fy": 40, "cx": 24, "cy": 16, "width": 48, "height": 32}, np.eye(4)
            )
            r = await ep.step(0, _frame(), **_step_kwargs())
            assert r.action_steps.tolist() == list(range(CHUNK))
            async with ep.stream() as s:
                for t in range(1, 4):
                    assert (await s.step(t, _frame(), **_step_kwargs())).step_index == t
                with pytest.raises(PolicyError) as ei:
                    await s.step(BAD_STEP, _frame(), **_step_kwargs())
                assert ei.value.code == grpc.StatusCode.INVALID_ARGUMENT
                assert (await s.step(4, _frame(), **_step_kwargs())).step_index == 4
            with pytest.raises(PolicyError) as ei:
                await c.step("ep", BAD_STEP, _frame(), **_step_kwargs())
            assert ei.value.details.startswith("wrist_rgb.jpeg")
            ws = await ep.world_state()
            assert ws["weights"].shape == (5,)
            assert (await ep.end(success=True)).success is True

    asyncio.run(main())
    assert fake.calls["Step"] == 3  # 1 injected UNAVAILABLE + retry, + the BAD_STEP call
    assert all(md.get("authorization") == f"Bearer {TOKEN}" for md in fake.metadata)


def test_async_deadlines(fake) -> None:
    fake.slow_s = 1.0

    async def main() -> None:
        async with AsyncPolicyClient(fake.target, timeout_s=0.25) as c:
            with pytest.raises(PolicyError) as ei:
                await c.step("ep", SLOW_STEP, _frame(), **_step_kwargs())
            assert ei.value.code == grpc.StatusCode.DEADLINE_EXCEEDED
            s = c.stream("ep")
            with pytest.raises(PolicyError) as ei:
                await s.step(SLOW_STEP, _frame(), **_step_kwargs())
            assert ei.value.code == grpc.StatusCode.DEADLINE_EXCEEDED
            assert (await s.step(0, _frame(), **_step_kwargs())).step_index == 0
            await s.close()

    asyncio.run(main())


# ---- CLI -------------------------------------------------------------------------------------


def test_cli_smoke_and_info(fake, capsys) -> None:
    from atlasvla_client.cli import main

    assert main(["smoke", "--target", fake.target, "--token", TOKEN, "--steps", "4", "--unary"]) == 0
    assert main(["smoke", "--target", fake.target, "--steps", "3", "--stream", "--depth", "--encoding", "png"]) == 0
    out = capsys.readouterr().out
    assert "client round trip ms" in out and "server total ms" in out
    assert fake.calls["Step"] == 4 and fake.calls["StreamSteps"] == 1
    assert main(["info", "--target", fake.target]) == 0
    assert '"chunk_length": 16' in capsys.readouterr().out
    fake.unavailable["GetServerInfo"] = 10
    assert main(["info", "--target", fake.target, "--retries", "0"]) == 1
    assert "UNAVAILABLE" in capsys.readouterr().err


def test_cli_info_ends_quietly_when_its_reader_leaves_the_pipe(fake) -> None:
    import os
    import subprocess
    import sys

    r, w = os.pipe()
    os.close(r)  # the reader has left (as `atlasvla-client info ... | head -0`): every write fails
    try:
        cmd = [sys.executable, "-m", "atlasvla_client.cli", "info", "--target", fake.target]
        done = subprocess.run(cmd, stdout=w, stderr=subprocess.PIPE, text=True, timeout=120)
    finally:
        os.close(w)
    assert done.returncode == 141, done.stderr[-2000:]  # 128 + SIGPIPE
    assert "Traceback" not in done.stderr and "BrokenPipeError" not in done.stderr and "Exception" not in done.stderr
    assert fake.calls["GetServerInfo"] == 1  # it did ask the server; only the printing had no reader


# ---- configuration ---------------------------------------------------------------------------


@pytest.mark.parametrize(
    "kwargs",
    [
        {"image_encoding": "webp"},
        {"jpeg_quality": 0},
        {"timeout_s": 0},
        {"retries": -1},
        {"token": "a\nb"},
        {"token": ""},
    ],
)
def test_constructor_validation(kwargs: dict) -> None:
    with pytest.raises(ValueError):
        PolicyClient("127.0.0.1:1", **kwargs)


def test_max_message_bytes_enforced_client_side(fake) -> None:
    big = np.zeros((256, 256, 3), np.uint8)  # 196 KB raw
    with _client(fake, image_encoding="raw", max_message_bytes=64 * 1024, retries=0) as c:
        with pytest.raises(PolicyError) as ei:
            c.step("ep", 0, big, **_step_kwargs())
    assert ei.value.code == grpc.StatusCode.RESOURCE_EXHAUSTED
    assert fake.calls.get("Step", 0) == 0
