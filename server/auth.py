"""Caller identity: bearer tokens (``authorization: Bearer <token>`` metadata) or the mTLS client certificate.

``AuthInterceptor`` rejects calls of the protected service that carry no known bearer token
(UNAUTHENTICATED) before any handler runs; health and reflection stay open for probes. ``caller_identity``
maps a call to the identity that owns its episodes: the token's robot id, the client certificate's subject
when mTLS is on, else ``ANONYMOUS``.
"""

from __future__ import annotations

from typing import Any, Awaitable, Callable, Iterable, Optional

import grpc

from .errors import ServiceError
from .metrics import ServiceMetrics

__all__ = ["ANONYMOUS", "AuthInterceptor", "bearer_token", "caller_identity"]

#: The identity of callers when neither token auth nor mTLS is on.
ANONYMOUS = "anonymous"

_MISSING_TOKEN = "missing bearer token (metadata 'authorization: Bearer <token>')"


def bearer_token(metadata: Optional[Iterable[Any]]) -> Optional[str]:
    """The token of the first ``authorization`` metadata entry of the form ``Bearer <token>``, else None."""
    for item in metadata or ():
        key, value = item[0], item[1]
        if key == "authorization":
            if isinstance(value, bytes):
                value = value.decode("latin-1")
            parts = str(value).split(None, 1)
            if len(parts) == 2 and parts[0].lower() == "bearer":
                return parts[1].strip()
            return None
    return None


def _certificate_subject(context: grpc.aio.ServicerContext) -> Optional[str]:
    """The common name (or else the first subject alternative name) of the verified client certificate."""
    auth = context.auth_context()
    names = auth.get("x509_common_name") or auth.get("x509_subject_alternative_name")
    if not names:
        return None
    value = names[0]
    return value.decode() if isinstance(value, bytes) else str(value)


def caller_identity(context: grpc.aio.ServicerContext, tokens: Optional[dict[str, str]], mtls: bool) -> str:
    """The identity that owns the caller's episodes.

    With ``tokens`` the bearer token's robot id (UNAUTHENTICATED when the token is missing or unknown: the
    interceptor rejects those calls first, this covers a servicer mounted without it); with ``mtls`` the
    client certificate's subject; otherwise ``ANONYMOUS``.
    """
    if tokens is not None:
        robot = tokens.get(bearer_token(context.invocation_metadata()) or "")
        if robot is None:
            raise ServiceError(grpc.StatusCode.UNAUTHENTICATED, "missing or unknown bearer token")
        return robot
    if mtls:
        subject = _certificate_subject(context)
        if subject:
            return subject
    return ANONYMOUS


class AuthInterceptor(grpc.aio.ServerInterceptor):
    """Rejects calls of ``service`` (full name, e.g. ``atlasvla.v1.PolicyService``) without a known bearer
    token with UNAUTHENTICATED, counted in ``metrics``; other services pass through."""

    def __init__(self, tokens: dict[str, str], metrics: ServiceMetrics, service: str) -> None:
        self.tokens = tokens
        self.metrics = metrics
        self._prefix = f"/{service}/"

    def _deny(self, method: str, message: str) -> grpc.RpcMethodHandler:
        metrics = self.metrics

        async def deny(request_or_iterator: Any, context: grpc.aio.ServicerContext) -> None:
            metrics.error(grpc.StatusCode.UNAUTHENTICATED)
            await context.abort(grpc.StatusCode.UNAUTHENTICATED, message)

        if method.endswith("/StreamSteps"):
            return grpc.stream_stream_rpc_method_handler(deny)
        return grpc.unary_unary_rpc_method_handler(deny)

    async def intercept_service(
        self,
        continuation: Callable[[grpc.HandlerCallDetails], Awaitable[grpc.RpcMethodHandler]],
        handler_call_details: grpc.HandlerCallDetails,
    ) -> grpc.RpcMethodHandler:
        method = handler_call_details.method
        if method.startswith(self._prefix):
            token = bearer_token(handler_call_details.invocation_metadata)
            if token is None:
                return self._deny(method, _MISSING_TOKEN)
            if token not in self.tokens:
                return self._deny(method, "unknown bearer token")
        return await continuation(handler_call_details)
