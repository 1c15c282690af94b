"""Container health probe: ``python -m atlasvla.server.healthcheck`` exits 0 iff the server reports SERVING.

Uses the standard ``grpc.health.v1`` service, so it works for Docker ``HEALTHCHECK`` and Kubernetes exec probes
(Kubernetes' native ``grpc:`` probe speaks plaintext only; with TLS on, use this with ``--tls-ca``).

    python -m atlasvla.server.healthcheck                         # 127.0.0.1:$ATLASVLA_PORT (50051)
    python -m atlasvla.server.healthcheck --tls-ca /certs/ca.crt --server-name atlasvla.example
"""

from __future__ import annotations

import argparse
import os
import sys


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m atlasvla.server.healthcheck", description=__doc__.split("\n")[0])
    ap.add_argument("--target", default=f"127.0.0.1:{os.environ.get('ATLASVLA_PORT', '50051')}")
    ap.add_argument("--service", default="", help="health service name ('' = the whole server)")
    ap.add_argument("--tls-ca", default=None, help="PEM CA to verify a TLS server (enables TLS)")
    ap.add_argument("--tls-cert", default=None, help="client certificate for mTLS")
    ap.add_argument("--tls-key", default=None, help="client key for mTLS")
    ap.add_argument("--server-name", default=None, help="TLS name to verify (default: the target host)")
    ap.add_argument("--timeout", type=float, default=3.0)
    args = ap.parse_args(argv)

    import grpc
    from grpc_health.v1 import health_pb2, health_pb2_grpc

    if args.tls_ca:

        def read(path: str | None) -> bytes | None:
            if not path:
                return None
            with open(path, "rb") as f:
                return f.read()

        creds = grpc.ssl_channel_credentials(read(args.tls_ca), read(args.tls_key), read(args.tls_cert))
        opts = [("grpc.ssl_target_name_override", args.server_name)] if args.server_name else []
        channel = grpc.secure_channel(args.target, creds, options=opts)
    else:
        channel = grpc.insecure_channel(args.target)
    try:
        resp = health_pb2_grpc.HealthStub(channel).Check(
            health_pb2.HealthCheckRequest(service=args.service), timeout=args.timeout
        )
    except grpc.RpcError as exc:
        print(f"unhealthy: {exc.code().name}: {exc.details()}", file=sys.stderr)
        return 1
    finally:
        channel.close()
    name = health_pb2.HealthCheckResponse.ServingStatus.Name(resp.status)
    print(name)
    return 0 if resp.status == health_pb2.HealthCheckResponse.SERVING else 1


if __name__ == "__main__":
    raise SystemExit(main())
