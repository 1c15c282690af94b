"""Socket-free checks of the client's side of the fleet contract: the ``x-robot-id`` value and how a stream reset
by the routing proxy is classified."""

from __future__ import annotations

import grpc
import pytest

from atlasvla_client import ROBOT_ID_METADATA_KEY, PolicyError
from atlasvla_client.base import ClientBase, robot_id_metadata_value
from atlasvla_client.retry import RetryPolicy


class _RpcFailure(grpc.RpcError):
    """Stand-in for the error grpc raises: a status code and details."""

    def __init__(self, code: grpc.StatusCode, details: str) -> None:
        self._code, self._details = code, details

    def code(self) -> grpc.StatusCode:
        return self._code

    def details(self) -> str:
        return self._details


def _failing(exc: grpc.RpcError):
    def attempt() -> None:
        raise exc

    return attempt


@pytest.mark.parametrize(
    "robot_id, value",
    [("arm-1", "arm-1"), ("cell3/arm:2", "cell3/arm:2"), ("two words", "two%20words"), ("bras-\u00e9", "bras-%C3%A9")],
)
def test_robot_id_metadata_value(robot_id, value):
    assert robot_id_metadata_value(robot_id) == value


def test_the_robot_id_option_wins_and_episodes_keep_their_robot():
    fixed = ClientBase("127.0.0.1:1", robot_id="arm-7", token="tok")
    assert fixed.call_metadata("any") == (("authorization", "Bearer tok"), (ROBOT_ID_METADATA_KEY, "arm-7"))
    client = ClientBase("127.0.0.1:1")
    assert client.routing_key() == ""
    client._remember_route("ep-a", "arm-a")
    client._remember_route("ep-b", "arm-b")
    assert [client.routing_key(e) for e in ("ep-a", "ep-b", "unknown")] == ["arm-a", "arm-b", "arm-b"]
    client._forget_route("ep-a")
    assert client.routing_key("ep-a") == "arm-b"


def test_a_stream_reset_by_the_proxy_counts_as_unavailable():
    reset = _RpcFailure(grpc.StatusCode.INTERNAL, "Stream removed (RST_STREAM (Received RST_STREAM with error code 2))")
    attempts = []

    def attempt() -> str:
        attempts.append(1)
        if len(attempts) == 1:
            raise reset
        raise _RpcFailure(grpc.StatusCode.NOT_FOUND, "episode ep_x not found")

    with pytest.raises(PolicyError) as err:  # retried once, then the replica that answered does not know it
        RetryPolicy(retries=2, backoff_initial_s=0.0).call(attempt, "StreamSteps")
    assert len(attempts) == 2 and err.value.code == grpc.StatusCode.NOT_FOUND

    with pytest.raises(PolicyError) as err:
        RetryPolicy(retries=0).call(_failing(reset), "StreamSteps")
    assert err.value.code == grpc.StatusCode.UNAVAILABLE

    internal = _RpcFailure(grpc.StatusCode.INTERNAL, "internal error in Step for episode ep_x")
    with pytest.raises(PolicyError) as err:  # a server's own INTERNAL status is not retried
        RetryPolicy(retries=2, backoff_initial_s=0.0).call(_failing(internal), "Step")
    assert err.value.code == grpc.StatusCode.INTERNAL
