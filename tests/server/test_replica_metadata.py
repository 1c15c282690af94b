"""The fleet's metadata contract on loopback: every response names its replica (``x-atlasvla-replica``), and the
client sends the routing key ``x-robot-id`` on every call, streams included.

What the client sends is recorded by a pass-through gRPC server (bytes in, bytes out) between the real client and
a real server.
"""

from __future__ import annotations

import asyncio
import json
import socket
from concurrent import futures
from typing import Any, Iterator

import grpc
import numpy as np
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc

from atlasvla.server.settings import ServerSettings, add_settings_arguments, settings_from_args
from atlasvla_client import REPLICA_METADATA_KEY, ROBOT_ID_METADATA_KEY, AsyncPolicyClient, PolicyClient, StepInput
from atlasvla_client._proto import policy_pb2 as pb

from .server_helpers import H, W, ee_pose, frame, rpc_error, start_request, step_request, stub_for

REPLICA = "replica-test-7"
INTRINSICS = {"fx": 60.0, "fy": 60.0, "cx": W / 2, "cy": H / 2, "width": W, "height": H}
HAND_TO_CAMERA = np.eye(4)


def replica_of(*metadata_lists: Any) -> list[str]:
    """The ``x-atlasvla-replica`` values in the given metadata sequences."""
    return [m.value for md in metadata_lists for m in (md or ()) if m.key == REPLICA_METADATA_KEY]


def test_every_response_names_the_replica(make_server):
    srv = make_server(replica_name=REPLICA)
    stub, ch = stub_for(srv.target)
    with ch:
        _, call = stub.GetServerInfo.with_call(pb.GetServerInfoRequest())
        assert replica_of(call.initial_metadata()) == [REPLICA]
        start, call = stub.StartEpisode.with_call(start_request(seed=1))
        assert replica_of(call.initial_metadata()) == [REPLICA]
        eid = start.episode_id
        _, call = stub.Step.with_call(step_request(eid, 0, seed=1))
        assert replica_of(call.initial_metadata()) == [REPLICA]
        _, call = stub.GetWorldState.with_call(pb.GetWorldStateRequest(episode_id=eid))
        assert replica_of(call.initial_metadata()) == [REPLICA]

        stream = stub.StreamSteps(iter([step_request(eid, 1, seed=1), step_request(eid, 2, seed=1)]))
        assert replica_of(stream.initial_metadata()) == [REPLICA]
        assert [r.step_index for r in stream] == [1, 2]

        _, call = stub.EndEpisode.with_call(pb.EndEpisodeRequest(episode_id=eid))
        assert replica_of(call.initial_metadata()) == [REPLICA]

        # An error status carries it too: a trailers-only response, the single header block the client gets.
        err = rpc_error(stub.Step, step_request("ep_unknown", 0))
        assert err.code() == grpc.StatusCode.NOT_FOUND
        assert replica_of(err.initial_metadata(), err.trailing_metadata()) == [REPLICA]
        stream = stub.StreamSteps(iter([step_request("ep_unknown", 0)]))
        err = rpc_error(list, stream)
        assert err.code() == grpc.StatusCode.NOT_FOUND
        assert REPLICA in replica_of(err.initial_metadata(), err.trailing_metadata())

        # Other services of the server: the health probe.
        _, call = health_pb2_grpc.HealthStub(ch).Check.with_call(health_pb2.HealthCheckRequest(service=""))
        assert replica_of(call.initial_metadata()) == [REPLICA]


def test_auth_denials_name_the_replica(make_server, tmp_path):
    tokens = tmp_path / "tokens.json"
    tokens.write_text(json.dumps({"tok-a": "arm-a"}))
    srv = make_server(replica_name=REPLICA, auth_tokens_file=str(tokens))
    stub, ch = stub_for(srv.target)
    with ch:
        for metadata in (None, (("authorization", "Bearer wrong"),)):
            err = rpc_error(stub.GetServerInfo, pb.GetServerInfoRequest(), metadata=metadata)
            assert err.code() == grpc.StatusCode.UNAUTHENTICATED
            assert replica_of(err.initial_metadata(), err.trailing_metadata()) == [REPLICA]
        _, call = stub.GetServerInfo.with_call(pb.GetServerInfoRequest(), metadata=(("authorization", "Bearer tok-a"),))
        assert replica_of(call.initial_metadata()) == [REPLICA]


def test_replica_name_setting(monkeypatch):
    import argparse

    monkeypatch.delenv("ATLASVLA_REPLICA_NAME", raising=False)
    assert ServerSettings().replica_name == socket.gethostname()
    monkeypatch.setenv("ATLASVLA_REPLICA_NAME", "atlasvla-2")
    assert ServerSettings().replica_name == "atlasvla-2"
    parser = argparse.ArgumentParser()
    add_settings_arguments(parser)
    assert settings_from_args(parser.parse_args(["--replica-name", "edge-1"])).replica_name == "edge-1"
    for bad in ("", "two words", "line\nbreak"):
        with pytest.raises(ValueError):
            ServerSettings(replica_name=bad)


class MetadataTap:
    """A pass-through gRPC server in front of ``target``: forwards every call's bytes, the bearer token and the
    routing key, and records each call's method and request metadata."""

    FORWARDED = ("authorization", ROBOT_ID_METADATA_KEY)

    def __init__(self, target: str) -> None:
        self.calls: list[tuple[str, dict[str, str]]] = []
        self._channel = grpc.insecure_channel(target)
        self._server = grpc.server(futures.ThreadPoolExecutor(max_workers=8))
        self._server.add_generic_rpc_handlers((_TapHandler(self),))
        self.port = self._server.add_insecure_port("127.0.0.1:0")
        self._server.start()

    @property
    def target(self) -> str:
        return f"127.0.0.1:{self.port}"

    def record(self, method: str, metadata: Any) -> tuple[tuple[str, str], ...]:
        md = {str(k): str(v) for k, v in metadata}
        self.calls.append((method.rsplit("/", 1)[1], md))
        return tuple((k, md[k]) for k in self.FORWARDED if k in md)

    def unary(self, method: str) -> grpc.RpcMethodHandler:
        def handle(request: bytes, context: grpc.ServicerContext) -> bytes:
            forwarded = self.record(method, context.invocation_metadata())
            try:
                response, call = self._channel.unary_unary(method).with_call(request, metadata=forwarded)
            except grpc.RpcError as exc:
                context.abort(exc.code(), exc.details() or "")
            context.send_initial_metadata(call.initial_metadata())
            return response

        return grpc.unary_unary_rpc_method_handler(handle)

    def stream(self, method: str) -> grpc.RpcMethodHandler:
        def handle(requests: Iterator[bytes], context: grpc.ServicerContext) -> Iterator[bytes]:
            forwarded = self.record(method, context.invocation_metadata())
            call = self._channel.stream_stream(method)(requests, metadata=forwarded)
            try:
                context.send_initial_metadata(call.initial_metadata())
                yield from call
            except grpc.RpcError as exc:
                context.abort(exc.code(), exc.details() or "")

        return grpc.stream_stream_rpc_method_handler(handle)

    def robot_ids(self) -> list[tuple[str, str | None]]:
        """(method, the ``x-robot-id`` it carried or None) of every recorded call, in order."""
        return [(m, md.get(ROBOT_ID_METADATA_KEY)) for m, md in self.calls]

    def close(self) -> None:
        self._server.stop(grace=1.0).wait()
        self._channel.close()


class _TapHandler(grpc.GenericRpcHandler):
    def __init__(self, tap: MetadataTap) -> None:
        self.tap = tap

    def service(self, handler_call_details: grpc.HandlerCallDetails) -> grpc.RpcMethodHandler:
        method = handler_call_details.method
        return self.tap.stream(method) if method.endswith("/StreamSteps") else self.tap.unary(method)


@pytest.fixture
def tap(server):
    t = MetadataTap(server.target)
    yield t
    t.close()


def _inp(t: int, seed: int = 0) -> StepInput:
    return StepInput(t, frame(seed, t), ee_pose(t), 0.0)


def _episode(client: PolicyClient, robot_id: str = "", seed: int = 0) -> None:
    """One episode through every kind of call: unary step, memory-only step, stream steps, world state, end."""
    ep = client.start_episode("put the red cube in the bowl", INTRINSICS, HAND_TO_CAMERA, robot_id=robot_id, seed=seed)
    client.step(ep.episode_id, _inp(0, seed))
    client.observe(ep.episode_id, _inp(1, seed))
    with client.stream(ep.episode_id) as stream:
        stream.step(_inp(2, seed))
        stream.step(_inp(3, seed))
    client.world_state(ep.episode_id)
    client.end_episode(ep.episode_id)


EPISODE_METHODS = ["StartEpisode", "Step", "Step", "StreamSteps", "GetWorldState", "EndEpisode"]


def test_client_sends_the_robot_id_option_on_every_call(tap):
    with PolicyClient(tap.target, robot_id="arm-7") as client:
        client.server_info()
        _episode(client, robot_id="another-name")  # the option wins over start_episode's robot_id
    assert tap.robot_ids() == [(m, "arm-7") for m in ["GetServerInfo", *EPISODE_METHODS]]


def test_client_routes_by_the_start_episode_robot_id(tap):
    with PolicyClient(tap.target) as client:
        client.server_info()  # nothing known yet: an empty key
        _episode(client, robot_id="arm-9")
        client.server_info()  # the latest robot id
        # Two robots' episodes on one client: each episode's calls carry its own robot id.
        a = client.start_episode("pick", INTRINSICS, HAND_TO_CAMERA, robot_id="arm-a")
        b = client.start_episode("pick", INTRINSICS, HAND_TO_CAMERA, robot_id="bras-\u00e9")
        client.step(a.episode_id, _inp(0))
        client.step(b.episode_id, _inp(0, seed=1))
        client.end_episode(a.episode_id)
        client.end_episode(b.episode_id)
    encoded = "bras-%C3%A9"  # non-ASCII robot ids are percent-encoded into a valid metadata value
    assert tap.robot_ids() == [
        ("GetServerInfo", ""),
        *[(m, "arm-9") for m in EPISODE_METHODS],
        ("GetServerInfo", "arm-9"),
        ("StartEpisode", "arm-a"),
        ("StartEpisode", encoded),
        ("Step", "arm-a"),
        ("Step", encoded),
        ("EndEpisode", "arm-a"),
        ("EndEpisode", encoded),
    ]


def test_async_client_sends_the_robot_id_on_every_call(tap):
    async def run() -> None:
        async with AsyncPolicyClient(tap.target) as client:
            ep = await client.start_episode("pick", INTRINSICS, HAND_TO_CAMERA, robot_id="arm-async")
            await client.step(ep.episode_id, _inp(0))
            async with client.stream(ep.episode_id) as stream:
                await stream.step(_inp(1))
            await client.world_state(ep.episode_id)
            await client.end_episode(ep.episode_id)
        async with AsyncPolicyClient(tap.target, robot_id="arm-fixed") as client:
            await client.server_info()

    asyncio.run(run())
    methods = ["StartEpisode", "Step", "StreamSteps", "GetWorldState", "EndEpisode"]
    assert tap.robot_ids() == [*[(m, "arm-async") for m in methods], ("GetServerInfo", "arm-fixed")]
