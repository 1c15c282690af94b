"""Token auth (owner isolation), TLS and mTLS on a real loopback server."""

from __future__ import annotations

import json
import shutil

import grpc
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc

from atlasvla_client._proto import policy_pb2 as pb

from ..tls_helpers import make_pki
from .server_helpers import rpc_error, start_request, step_request, stub_for

A = [("authorization", "Bearer token-alpha")]
B = [("authorization", "Bearer token-bravo")]


@pytest.fixture
def tokens_file(tmp_path):
    p = tmp_path / "tokens.json"
    p.write_text(json.dumps({"token-alpha": "robot-a", "token-bravo": "robot-b"}))
    return str(p)


def test_owner_isolation_with_two_tokens(make_server, tokens_file):
    srv = make_server(auth_tokens_file=tokens_file)
    stub, ch = stub_for(srv.target)
    # no token / unknown token
    err = rpc_error(stub.StartEpisode, start_request(50))
    assert err.code() == grpc.StatusCode.UNAUTHENTICATED and "bearer" in err.details()
    err = rpc_error(stub.GetServerInfo, pb.GetServerInfoRequest(), metadata=[("authorization", "Bearer nope")])
    assert err.code() == grpc.StatusCode.UNAUTHENTICATED
    err = rpc_error(lambda: list(stub.StreamSteps(iter([step_request("x", 0)]))))
    assert err.code() == grpc.StatusCode.UNAUTHENTICATED
    # health stays open for probes
    h = health_pb2_grpc.HealthStub(ch).Check(health_pb2.HealthCheckRequest(service=""))
    assert h.status == health_pb2.HealthCheckResponse.SERVING

    ea = stub.StartEpisode(start_request(50, robot_id="spoofed"), metadata=A).episode_id
    eb = stub.StartEpisode(start_request(51), metadata=B).episode_id
    assert stub.Step(step_request(ea, 0, 50), metadata=A).step_index == 0
    # robot B cannot touch robot A's episode, by any RPC
    for call in (
        lambda: stub.Step(step_request(ea, 1, 50), metadata=B),
        lambda: list(stub.StreamSteps(iter([step_request(ea, 1, 50)]), metadata=B)),
        lambda: stub.GetWorldState(pb.GetWorldStateRequest(episode_id=ea), metadata=B),
        lambda: stub.EndEpisode(pb.EndEpisodeRequest(episode_id=ea), metadata=B),
    ):
        err = rpc_error(call)
        assert err.code() == grpc.StatusCode.PERMISSION_DENIED, err.details()
        assert "another robot" in err.details()
    err = rpc_error(stub.Step, step_request(ea, 1, 50))  # and no token at all
    assert err.code() == grpc.StatusCode.UNAUTHENTICATED
    # A's episode is undisturbed; B's works for B
    assert stub.Step(step_request(ea, 1, 50), metadata=A).step_index == 1
    assert stub.Step(step_request(eb, 0, 51), metadata=B).step_index == 0
    assert stub.EndEpisode(pb.EndEpisodeRequest(episode_id=ea), metadata=A).steps == 2
    errors = srv.server.metrics.errors
    assert errors.labels(code="PERMISSION_DENIED")._value.get() == 4
    assert errors.labels(code="UNAUTHENTICATED")._value.get() >= 4
    ch.close()


def test_tokens_file_text_format(tmp_path):
    from atlasvla.server.settings import load_auth_tokens

    p = tmp_path / "tokens.txt"
    p.write_text("# token robot\nabc123 arm-1\n\n  def456   arm-2  # lab B\n")
    assert load_auth_tokens(p) == {"abc123": "arm-1", "def456": "arm-2"}
    p.write_text("only-one-column\n")
    with pytest.raises(ValueError):
        load_auth_tokens(p)


@pytest.fixture(scope="module")
def pki(tmp_path_factory):
    """A CA, a server cert for localhost/127.0.0.1 and a client cert, made with the openssl CLI."""
    if shutil.which("openssl") is None:
        pytest.skip("openssl CLI not available")
    leaves = {
        "server": ("localhost", "subjectAltName=DNS:localhost,IP:127.0.0.1"),
        "client": ("robot-mtls", "extendedKeyUsage=clientAuth"),
    }
    return make_pki(tmp_path_factory.mktemp("pki"), ca_cn="atlasvla-test-ca", leaves=leaves, suffix=".crt")


def test_tls(make_server, pki):
    srv = make_server(tls_cert=str(pki / "server.crt"), tls_key=str(pki / "server.key"))
    creds = grpc.ssl_channel_credentials(root_certificates=(pki / "ca.crt").read_bytes())
    stub, ch = stub_for(f"localhost:{srv.port}", creds)
    eid = stub.StartEpisode(start_request(60)).episode_id
    rs = list(stub.StreamSteps(iter([step_request(eid, i, 60) for i in range(2)])))
    assert [r.step_index for r in rs] == [0, 1]
    ch.close()
    # a plaintext client cannot talk to it
    stub, ch = stub_for(f"127.0.0.1:{srv.port}")
    err = rpc_error(stub.GetServerInfo, pb.GetServerInfoRequest(), timeout=5)
    assert err.code() == grpc.StatusCode.UNAVAILABLE
    ch.close()


def test_mtls(make_server, pki):
    srv = make_server(
        tls_cert=str(pki / "server.crt"), tls_key=str(pki / "server.key"), tls_client_ca=str(pki / "ca.crt")
    )
    root = (pki / "ca.crt").read_bytes()
    creds = grpc.ssl_channel_credentials(
        root_certificates=root,
        private_key=(pki / "client.key").read_bytes(),
        certificate_chain=(pki / "client.crt").read_bytes(),
    )
    stub, ch = stub_for(f"localhost:{srv.port}", creds)
    eid = stub.StartEpisode(start_request(61)).episode_id
    assert stub.Step(step_request(eid, 0, 61)).step_index == 0
    ep = srv.server.store._episodes[eid]
    assert ep.owner == "robot-mtls"  # identity from the client certificate
    ch.close()
    # without a client certificate the handshake fails
    stub, ch = stub_for(f"localhost:{srv.port}", grpc.ssl_channel_credentials(root_certificates=root))
    err = rpc_error(stub.GetServerInfo, pb.GetServerInfoRequest(), timeout=5)
    assert err.code() == grpc.StatusCode.UNAVAILABLE
    ch.close()
