"""The servicer's handlers called directly, without sockets: a real Batcher with the real tiny policy, a real
EpisodeStore and ServiceMetrics, and ``StandInContext`` in place of grpc's ServicerContext."""

from __future__ import annotations

import asyncio
from typing import Any, Awaitable, Callable, Iterable, Optional

import grpc
import numpy as np
import pytest

from atlasvla_client._proto import policy_pb2 as pb

from .server_helpers import H, W, make_settings, start_request, step_request


class Aborted(Exception):
    """Raised by StandInContext.abort, as grpc's abort raises to end the call."""


class StandInContext:
    """Stands in for grpc.aio.ServicerContext in socket-free tests: it carries the call's metadata, records
    the code and message a handler aborts with (and raises, like grpc's ``abort``), and serves ``read`` /
    ``write`` of a stream from a list of requests."""

    def __init__(self, metadata: Iterable[tuple[str, str]] = (), requests: Iterable[Any] = ()) -> None:
        self.metadata = tuple(metadata)
        self.code: Optional[grpc.StatusCode] = None
        self.details = ""
        self.requests = list(requests)
        self.written: list[Any] = []

    def invocation_metadata(self) -> tuple[tuple[str, str], ...]:
        return self.metadata

    def auth_context(self) -> dict[str, list[bytes]]:
        return {}

    async def abort(self, code: grpc.StatusCode, details: str = "") -> None:
        self.code, self.details = code, details
        raise Aborted(f"{code.name}: {details}")

    async def read(self) -> Any:
        return self.requests.pop(0) if self.requests else grpc.aio.EOF

    async def write(self, message: Any) -> None:
        self.written.append(message)


async def fails(ctx: StandInContext, call: Awaitable[Any]) -> None:
    """Await a handler call that must end by aborting ``ctx``."""
    with pytest.raises(Aborted):
        await call
    assert ctx.code is not None


@pytest.fixture
def run_servicer(policy) -> Callable[..., None]:
    """``run_servicer(body, tokens=None, **settings)``: ``await body(servicer)`` with a started worker."""
    from atlasvla.server.batcher import Batcher
    from atlasvla.server.episode_store import EpisodeStore
    from atlasvla.server.metrics import ServiceMetrics
    from atlasvla.server.servicer import PolicyServicer, ServedModel

    def run(body: Callable[[PolicyServicer], Awaitable[None]], tokens: Optional[dict] = None, **overrides) -> None:
        async def main() -> None:
            settings = make_settings(**overrides)
            batcher = Batcher(lambda: policy, max_batch=settings.max_batch, max_wait_ms=0.0, threads=1)
            store = EpisodeStore(settings.max_episodes, settings.episode_idle_timeout_s)
            servicer = PolicyServicer(settings, batcher, store, ServiceMetrics(), tokens)
            batcher.start()
            try:
                servicer.model = ServedModel.describe(await batcher.wait_loaded(), settings)
                await body(servicer)
            finally:
                await asyncio.get_running_loop().run_in_executor(None, batcher.stop)

        asyncio.run(main())

    return run


def errors(servicer, code: grpc.StatusCode) -> float:
    return servicer.metrics.errors.labels(code=code.name)._value.get()


def test_an_episode_through_the_handlers(run_servicer, policy):
    async def body(servicer) -> None:
        ctx = StandInContext()
        info = await servicer.GetServerInfo(pb.GetServerInfoRequest(), ctx)
        assert info.chunk_length == policy.config.chunk_len and info.preset == "tiny"
        start = await servicer.StartEpisode(start_request(1, robot_id="arm-7"), ctx)
        eid = start.episode_id
        ep = servicer.store.get(eid, "anonymous")
        assert ep.robot_id == "arm-7" and ep.spec.width == W and ep.spec.height == H and ep.spec.seed == 1
        r0 = await servicer.Step(step_request(eid, 0, 1), ctx)
        assert r0.step_index == 0 and len(r0.actions) == policy.config.chunk_len
        memory_only = step_request(eid, 1, 1)
        memory_only.memory_only = True
        r1 = await servicer.Step(memory_only, ctx)
        assert r1.step_index == 1 and len(r1.actions) == 0 and r1.memory.world_tokens >= r0.memory.world_tokens
        again = await servicer.Step(memory_only, ctx)
        assert again.replayed and servicer.metrics.replays._value.get() == 1
        world = await servicer.GetWorldState(pb.GetWorldStateRequest(episode_id=eid), ctx)
        assert world.step_index == 1 and world.capacity == policy.config.world_capacity
        summary = await servicer.EndEpisode(pb.EndEpisodeRequest(episode_id=eid, success=True), ctx)
        assert summary.steps == 2 and summary.success and 0 < summary.latency.p50_ms <= summary.latency.max_ms
        assert ctx.code is None
        assert servicer.metrics.steps._value.get() == 2
        assert servicer.metrics.episodes_started._value.get() == 1
        assert servicer.metrics.episodes_ended._value.get() == 1
        assert eid not in servicer.store

    run_servicer(body)


def test_invalid_step_aborts_naming_the_field_and_leaves_the_episode(run_servicer):
    async def body(servicer) -> None:
        eid = (await servicer.StartEpisode(start_request(2), StandInContext())).episode_id
        bad = step_request(eid, 0, 2)
        for i in (0, 5, 10):
            bad.proprio.ee_pose.values[i] *= 1.2
        ctx = StandInContext()
        await fails(ctx, servicer.Step(bad, ctx))
        assert ctx.code == grpc.StatusCode.INVALID_ARGUMENT and ctx.details.startswith("proprio.ee_pose:")
        assert "Traceback" not in ctx.details
        assert errors(servicer, grpc.StatusCode.INVALID_ARGUMENT) == 1
        assert servicer.store.get(eid, "anonymous").next_step == 0
        ok = await servicer.Step(step_request(eid, 0, 2), StandInContext())
        assert ok.step_index == 0 and not ok.replayed

    run_servicer(body)


def test_invalid_start_aborts_naming_the_field(run_servicer):
    async def body(servicer) -> None:
        req = start_request(3)
        req.intrinsics.width = 0
        ctx = StandInContext()
        await fails(ctx, servicer.StartEpisode(req, ctx))
        assert ctx.code == grpc.StatusCode.INVALID_ARGUMENT and ctx.details.startswith("intrinsics.width:")
        assert len(servicer.store) == 0

    run_servicer(body)


def test_out_of_order_and_unknown_episode(run_servicer):
    async def body(servicer) -> None:
        eid = (await servicer.StartEpisode(start_request(4), StandInContext())).episode_id
        ctx = StandInContext()
        await fails(ctx, servicer.Step(step_request(eid, 1, 4), ctx))
        assert ctx.code == grpc.StatusCode.FAILED_PRECONDITION and "must be 0" in ctx.details
        ctx = StandInContext()
        await fails(ctx, servicer.Step(step_request("ep_unknown", 0, 4), ctx))
        assert ctx.code == grpc.StatusCode.NOT_FOUND and "not found" in ctx.details
        ctx = StandInContext()
        await fails(ctx, servicer.GetWorldState(pb.GetWorldStateRequest(episode_id=""), ctx))
        assert ctx.code == grpc.StatusCode.INVALID_ARGUMENT and ctx.details.startswith("episode_id:")

    run_servicer(body)


def test_loading_and_draining_are_unavailable(run_servicer):
    async def body(servicer) -> None:
        model, servicer.model = servicer.model, None
        ctx = StandInContext()
        await fails(ctx, servicer.StartEpisode(start_request(5), ctx))
        assert ctx.code == grpc.StatusCode.UNAVAILABLE and "loading" in ctx.details
        ctx = StandInContext()
        await fails(ctx, servicer.GetServerInfo(pb.GetServerInfoRequest(), ctx))
        assert ctx.code == grpc.StatusCode.UNAVAILABLE
        servicer.model = model
        eid = (await servicer.StartEpisode(start_request(5), StandInContext())).episode_id
        servicer.draining = True
        ctx = StandInContext()
        await fails(ctx, servicer.StartEpisode(start_request(6), ctx))
        assert ctx.code == grpc.StatusCode.UNAVAILABLE and "draining" in ctx.details
        assert (await servicer.Step(step_request(eid, 0, 5), StandInContext())).step_index == 0  # live ones go on

    run_servicer(body)


def test_token_identity_owns_episodes(run_servicer):
    a = [("authorization", "Bearer tok-a")]
    b = [("authorization", "Bearer tok-b")]

    async def body(servicer) -> None:
        start = await servicer.StartEpisode(start_request(7, robot_id="spoofed"), StandInContext(a))
        ep = servicer.store.get(start.episode_id, "robot-a")
        assert ep.owner == ep.robot_id == "robot-a"  # the token's robot id, not the caller's label
        for call in (
            lambda ctx: servicer.Step(step_request(ep.episode_id, 0, 7), ctx),
            lambda ctx: servicer.GetWorldState(pb.GetWorldStateRequest(episode_id=ep.episode_id), ctx),
            lambda ctx: servicer.EndEpisode(pb.EndEpisodeRequest(episode_id=ep.episode_id), ctx),
        ):
            ctx = StandInContext(b)
            await fails(ctx, call(ctx))
            assert ctx.code == grpc.StatusCode.PERMISSION_DENIED and "another robot" in ctx.details
        ctx = StandInContext([("authorization", "Bearer nope")])
        await fails(ctx, servicer.Step(step_request(ep.episode_id, 0, 7), ctx))
        assert ctx.code == grpc.StatusCode.UNAUTHENTICATED
        assert (await servicer.Step(step_request(ep.episode_id, 0, 7), StandInContext(a))).step_index == 0

    run_servicer(body, tokens={"tok-a": "robot-a", "tok-b": "robot-b"})


def test_stream_answers_in_order_until_the_first_failure(run_servicer, policy):
    async def body(servicer) -> None:
        eid = (await servicer.StartEpisode(start_request(8), StandInContext())).episode_id
        memory_only = step_request(eid, 1, 8)
        memory_only.memory_only = True
        requests = [step_request(eid, 0, 8), memory_only, step_request(eid, 5, 8), step_request(eid, 2, 8)]
        ctx = StandInContext(requests=requests)
        await fails(ctx, servicer.StreamSteps(iter(()), ctx))
        assert [r.step_index for r in ctx.written] == [0, 1]
        assert [len(r.actions) for r in ctx.written] == [policy.config.chunk_len, 0]
        assert ctx.code == grpc.StatusCode.FAILED_PRECONDITION and "expected 2" in ctx.details
        ctx = StandInContext(requests=[step_request(eid, 2, 8)])
        await servicer.StreamSteps(iter(()), ctx)  # ends at EOF
        assert [r.step_index for r in ctx.written] == [2] and ctx.code is None

    run_servicer(body)


def test_model_failure_is_internal_without_details(run_servicer, policy):
    async def body(servicer) -> None:
        eid = (await servicer.StartEpisode(start_request(9), StandInContext())).episode_id
        bad = step_request(eid, 0, 9)
        ctx = StandInContext()
        real_step = policy.observe

        def exploding(state, obs, sample=True):
            raise RuntimeError("simulated model failure (secret detail)")

        policy.observe = exploding
        try:
            await fails(ctx, servicer.Step(bad, ctx))
        finally:
            del policy.observe  # restore the bound method
        assert policy.observe == real_step
        assert ctx.code == grpc.StatusCode.INTERNAL and eid in ctx.details and "secret" not in ctx.details
        assert servicer.store.get(eid, "anonymous").next_step == 0
        assert (await servicer.Step(bad, StandInContext())).step_index == 0

    run_servicer(body)


def test_validation_builds_the_models_shapes():
    from atlasvla.model.policy import EpisodeSpec, Observation
    from atlasvla.server.validation import MAX_IMAGE_SIDE, validate_start, validate_step

    spec = validate_start(start_request(11, instruction="  stack the cups  "))
    assert isinstance(spec, EpisodeSpec)
    assert spec.instruction == "stack the cups" and (spec.width, spec.height, spec.seed) == (W, H, 11)
    assert spec.hand_to_camera.shape == (4, 4)
    req = step_request("ep_x", 3, 11, encoding="raw")
    req.memory_only = True
    obs = validate_step(req, spec)
    assert isinstance(obs, Observation)
    assert obs.step == 3 and obs.rgb.shape == (H, W, 3) and obs.rgb.dtype == np.uint8
    assert obs.depth is not None and obs.depth.shape == (H, W) and obs.depth.dtype == np.float32
    assert obs.ee_pose.shape == (4, 4) and obs.gripper == 0.0
    # the frame-side limit is the wire contract's
    from atlasvla.server.errors import ServiceError

    assert MAX_IMAGE_SIDE == 4096
    big = start_request(11)
    big.intrinsics.width, big.intrinsics.cx = MAX_IMAGE_SIDE, MAX_IMAGE_SIDE / 2
    assert validate_start(big).width == MAX_IMAGE_SIDE
    big.intrinsics.width = MAX_IMAGE_SIDE + 1
    with pytest.raises(ServiceError) as ei:
        validate_start(big)
    assert ei.value.code == grpc.StatusCode.INVALID_ARGUMENT and ei.value.message.startswith("intrinsics.width:")
