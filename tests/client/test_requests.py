"""The request builder, the step input and the retry policy, without sockets."""

from __future__ import annotations

import asyncio
import time
from typing import List

import grpc
import numpy as np
import pytest

from atlasvla_client._proto import policy_pb2
from atlasvla_client.aio import AsyncPolicyClient
from atlasvla_client.client import PolicyClient
from atlasvla_client.errors import ContractError, PolicyError
from atlasvla_client.images import decode_image
from atlasvla_client.requests import RequestBuilder, StepInput, step_input
from atlasvla_client.retry import RetryPolicy
from atlasvla_client.tensors import proto_to_matrix

INTRINSICS = {"fx": 40, "fy": 40, "cx": 24, "cy": 16, "width": 48, "height": 32}


def _pose() -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = [0.4, 0.0, 0.3]
    return T


def _input(step: int = 3, **kw) -> StepInput:
    rgb = np.random.default_rng(step).integers(0, 256, (32, 48, 3), dtype=np.uint8)
    return StepInput(step, rgb, ee_pose=_pose(), gripper=0.5, **kw)


def test_step_request_fields() -> None:
    depth = np.full((32, 48), 700, np.uint16)
    inp = _input(7, depth=depth, joint_positions=(0.1, 0.2), timestamp=12.5)
    req = RequestBuilder(image_encoding="png").step("ep-1", inp)
    assert req.episode_id == "ep-1" and req.step_index == 7 and req.timestamp == 12.5
    assert req.memory_only is False
    np.testing.assert_array_equal(decode_image(req.wrist_rgb, expected_hw=(32, 48)), inp.rgb)
    assert req.depth.dtype == policy_pb2.DTYPE_UINT16  # millimetres stay millimetres
    np.testing.assert_array_equal(proto_to_matrix(req.proprio.ee_pose, field="ee_pose"), _pose())
    assert req.proprio.gripper == 0.5 and list(req.proprio.joint_positions) == pytest.approx([0.1, 0.2])


def test_memory_only_is_the_only_difference() -> None:
    b = RequestBuilder()
    inp = _input(timestamp=1.0)
    full, mem = b.step("ep", inp), b.step("ep", inp, memory_only=True)
    assert mem.memory_only and not full.memory_only
    mem.memory_only = False
    assert mem == full


def test_timestamp_defaults_to_now() -> None:
    t0 = time.time()
    req = RequestBuilder().step("ep", _input())
    assert t0 <= req.timestamp <= time.time()


def test_step_input_keyword_form_and_pass_through() -> None:
    inp = _input(timestamp=4.0)
    assert step_input(inp) is inp
    kw = step_input(3, inp.rgb, ee_pose=inp.ee_pose, gripper=0.5, depth=None, timestamp=4.0)
    assert (kw.step_index, kw.rgb is inp.rgb, kw.gripper, kw.joint_positions) == (3, True, 0.5, ())
    b = RequestBuilder()
    assert b.step("ep", kw) == b.step("ep", inp)
    with pytest.raises(TypeError):
        step_input(3, inp.rgb)  # ee_pose and gripper are required
    with pytest.raises(TypeError):
        step_input(inp, 4)  # a StepInput goes alone


def test_sync_and_async_clients_share_the_builder_configuration() -> None:
    kw = dict(image_encoding="raw", jpeg_quality=70, validate=False, rigid_tol=0.01)
    sync, aio = PolicyClient("127.0.0.1:1", **kw), AsyncPolicyClient("127.0.0.1:1", **kw)
    try:
        assert sync.requests == aio.requests == RequestBuilder("raw", 70, False, 0.01)
        inp = _input(timestamp=2.0)
        assert sync.requests.step("e", inp, memory_only=True) == aio.requests.step("e", inp, memory_only=True)
        assert sync.requests.start_episode("x", INTRINSICS, np.eye(4), "r", 4) == aio.requests.start_episode(
            "x", INTRINSICS, np.eye(4), "r", 4
        )
    finally:
        sync.close()


def test_validation_errors_name_the_field() -> None:
    b = RequestBuilder()
    with pytest.raises(ContractError) as ei:
        b.step("ep", _input(depth=np.zeros((2, 3, 1))))
    assert ei.value.field == "depth"
    with pytest.raises(ContractError) as ei:
        b.step("ep", _input(depth=np.zeros((2, 3), dtype=bool)))
    assert ei.value.field == "depth"
    with pytest.raises(ContractError) as ei:
        b.step("ep", StepInput(0, _input().rgb, ee_pose=np.diag([1.0, 1.0, -1.0, 1.0]), gripper=0.0))
    assert ei.value.field == "proprio.ee_pose"
    with pytest.raises(ContractError) as ei:
        b.start_episode("x", INTRINSICS, np.diag([1.0, 1.0, -1.0, 1.0]))
    assert ei.value.field == "hand_to_camera"
    # validate=False sends what it is given (the server still checks)
    assert RequestBuilder(validate=False).step("ep", StepInput(0, _input().rgb, _pose(), 2.0)).proprio.gripper == 2.0


@pytest.mark.parametrize("kwargs", [{"image_encoding": "webp"}, {"jpeg_quality": 0}, {"jpeg_quality": 101}])
def test_builder_configuration_checked(kwargs: dict) -> None:
    with pytest.raises(ValueError):
        RequestBuilder(**kwargs)


def test_end_request() -> None:
    assert not RequestBuilder.end_episode("ep").HasField("success")
    assert RequestBuilder.end_episode("ep", False).success is False


# ---- retry policy ----------------------------------------------------------------------------


class _Failure(grpc.RpcError):
    """A failed call as grpc raises it: an RpcError with a status code and details."""

    def __init__(self, code: grpc.StatusCode) -> None:
        self._code = code

    def code(self) -> grpc.StatusCode:
        return self._code

    def details(self) -> str:
        return f"injected {self._code.name}"


def _flaky(failures: List[grpc.StatusCode], calls: List[int]):
    def attempt() -> str:
        calls.append(1)
        if failures:
            raise _Failure(failures.pop(0))
        return "ok"

    return attempt


def test_retry_policy_retries_only_unavailable() -> None:
    policy = RetryPolicy(retries=2, backoff_initial_s=0.001, backoff_max_s=0.002)
    calls: List[int] = []
    assert policy.call(_flaky([grpc.StatusCode.UNAVAILABLE] * 2, calls), "Step") == "ok" and len(calls) == 3
    calls.clear()
    with pytest.raises(PolicyError) as ei:
        policy.call(_flaky([grpc.StatusCode.UNAVAILABLE] * 3, calls), "Step")
    assert ei.value.code == grpc.StatusCode.UNAVAILABLE and ei.value.method == "Step" and len(calls) == 3
    calls.clear()
    with pytest.raises(PolicyError) as ei:
        policy.call(_flaky([grpc.StatusCode.INTERNAL], calls), "Step")
    assert ei.value.code == grpc.StatusCode.INTERNAL and ei.value.details == "injected INTERNAL" and len(calls) == 1


def test_retry_policy_async_matches_sync() -> None:
    policy = RetryPolicy(retries=1, backoff_initial_s=0.001, backoff_max_s=0.002)
    calls: List[int] = []

    async def main() -> None:
        sync_attempt = _flaky([grpc.StatusCode.UNAVAILABLE], calls)

        async def attempt() -> str:
            return sync_attempt()

        assert await policy.call_async(attempt, "StreamSteps") == "ok"
        with pytest.raises(PolicyError):
            await policy.call_async(lambda: _raise(grpc.StatusCode.DEADLINE_EXCEEDED), "StreamSteps")

    async def _raise(code: grpc.StatusCode) -> str:
        raise _Failure(code)

    asyncio.run(main())
    assert len(calls) == 2


def test_retry_policy_backoff_and_configuration() -> None:
    policy = RetryPolicy(retries=0, backoff_initial_s=0.1, backoff_max_s=0.5)
    for attempt, hi in [(0, 0.1), (1, 0.2), (2, 0.4), (3, 0.5), (10, 0.5)]:
        assert hi * 0.5 <= policy.delay(attempt) <= hi
    with pytest.raises(ValueError):
        RetryPolicy(retries=-1)
