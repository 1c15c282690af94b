"""TLS and mutual TLS from the client side (root cert as path or bytes, client cert/key,
server_name_override), against a tiny in-test server. Skipped without the openssl CLI."""

from __future__ import annotations

import shutil
from concurrent import futures
from pathlib import Path

import grpc
import pytest

from atlasvla_client._proto import policy_pb2, policy_pb2_grpc
from atlasvla_client.client import PolicyClient
from atlasvla_client.errors import PolicyError
from tests.tls_helpers import make_pki

pytestmark = pytest.mark.skipif(shutil.which("openssl") is None, reason="openssl CLI not installed")


@pytest.fixture(scope="module")
def pki(tmp_path_factory) -> Path:
    leaves = {
        "server": ("policy.test", "subjectAltName=DNS:policy.test"),
        "client": ("robot-1", "subjectAltName=DNS:robot-1"),
    }
    return make_pki(tmp_path_factory.mktemp("pki"), ca_cn="test-ca", leaves=leaves)


class Info(policy_pb2_grpc.PolicyServiceServicer):
    def GetServerInfo(self, request, context):
        peer = context.auth_context().get("x509_common_name", [b""])[0].decode()
        return policy_pb2.ServerInfo(server_version=f"tls:{peer}")


def _server(pki: Path, require_client_auth: bool):
    server = grpc.server(futures.ThreadPoolExecutor(max_workers=2))
    policy_pb2_grpc.add_PolicyServiceServicer_to_server(Info(), server)
    creds = grpc.ssl_server_credentials(
        [((pki / "server.key").read_bytes(), (pki / "server.pem").read_bytes())],
        root_certificates=(pki / "ca.pem").read_bytes() if require_client_auth else None,
        require_client_auth=require_client_auth,
    )
    port = server.add_secure_port("127.0.0.1:0", creds)
    server.start()
    return server, f"127.0.0.1:{port}"


def test_tls_with_root_cert_path_and_bytes(pki: Path) -> None:
    server, target = _server(pki, require_client_auth=False)
    try:
        for root in (str(pki / "ca.pem"), (pki / "ca.pem").read_bytes(), pki / "ca.pem"):
            with PolicyClient(
                target, tls_root_cert=root, server_name_override="policy.test", timeout_s=5, retries=0
            ) as c:
                assert c.server_info().server_version.startswith("tls:")
        # wrong expected name: the handshake fails -> UNAVAILABLE, surfaced as PolicyError
        with PolicyClient(
            target, tls_root_cert=pki / "ca.pem", server_name_override="other.test", timeout_s=5, retries=0
        ) as c:
            with pytest.raises(PolicyError) as ei:
                c.server_info()
            assert ei.value.code == grpc.StatusCode.UNAVAILABLE
    finally:
        server.stop(None)


def test_mutual_tls(pki: Path) -> None:
    server, target = _server(pki, require_client_auth=True)
    try:
        with PolicyClient(
            target,
            tls_root_cert=pki / "ca.pem",
            tls_client_cert=pki / "client.pem",
            tls_client_key=pki / "client.key",
            server_name_override="policy.test",
            timeout_s=5,
            retries=0,
        ) as c:
            assert c.server_info().server_version == "tls:robot-1"
        with PolicyClient(
            target, tls_root_cert=pki / "ca.pem", server_name_override="policy.test", timeout_s=5, retries=0
        ) as c:
            with pytest.raises(PolicyError):
                c.server_info()  # no client certificate
    finally:
        server.stop(None)


def test_tls_argument_validation(pki: Path, tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="both"):
        PolicyClient("127.0.0.1:1", tls_client_cert=pki / "client.pem")
    with pytest.raises(ValueError, match="cannot read"):
        PolicyClient("127.0.0.1:1", tls_root_cert=tmp_path / "missing.pem")
    with pytest.raises(ValueError, match="tls=False"):
        PolicyClient("127.0.0.1:1", tls_root_cert=pki / "ca.pem", tls=False)
