"""Replica naming for a fleet: every response carries initial metadata ``x-atlasvla-replica: <name>``.

Episodes live in one server process, so a routing proxy in front of several replicas must send each robot to
the replica holding its episodes (consistent hashing on the client's ``x-robot-id`` metadata, see
``deploy/nginx/atlasvla.conf``). The replica header lets clients, proxies and tests see where a call landed.

``ReplicaInterceptor`` wraps every method handler of the server (the policy service, health, reflection and
the bearer-token denials of ``AuthInterceptor`` when it runs after this one). A call answered with a single
response sends the header together with that response, and a call ending in an error status carries it in that
status's metadata (a trailers-only response: the one header block the client gets). A streaming response sends
the header when the call starts. Nothing is sent early on unary calls so that a proxy in front can still turn a
replica that dies mid-call into its own error status (see ``deploy/nginx/atlasvla.conf``).
"""

from __future__ import annotations

import inspect
from typing import Any, AsyncIterator, Awaitable, Callable, Optional

import grpc

from atlasvla_client.base import REPLICA_METADATA_KEY

__all__ = ["REPLICA_METADATA_KEY", "ReplicaInterceptor"]

_Behavior = Callable[[Any, grpc.aio.ServicerContext], Any]


def _with_metadata(
    behavior: _Behavior, metadata: tuple[tuple[str, str], ...], streaming_response: bool
) -> Optional[_Behavior]:
    """``behavior`` answering with ``metadata`` (see the module docstring); None for a synchronous behavior."""
    if inspect.isasyncgenfunction(behavior):

        async def generate(request: Any, context: grpc.aio.ServicerContext) -> AsyncIterator[Any]:
            context.set_trailing_metadata(metadata)
            await context.send_initial_metadata(metadata)
            async for response in behavior(request, context):
                yield response

        return generate
    if not inspect.iscoroutinefunction(behavior):
        return None
    if streaming_response:  # responses written with context.write()

        async def stream(request: Any, context: grpc.aio.ServicerContext) -> Any:
            context.set_trailing_metadata(metadata)
            await context.send_initial_metadata(metadata)
            return await behavior(request, context)

        return stream

    async def unary(request: Any, context: grpc.aio.ServicerContext) -> Any:
        context.set_trailing_metadata(metadata)  # sent with an error status (context.abort)
        response = await behavior(request, context)
        await context.send_initial_metadata(metadata)
        return response

    return unary


class ReplicaInterceptor(grpc.aio.ServerInterceptor):
    """Makes every RPC of the server answer with initial metadata ``x-atlasvla-replica: <replica_name>``.

    Install it first in the interceptor list so that it also wraps the handlers later interceptors return.
    Handlers of every kind (unary and streaming) are wrapped when their behavior is a coroutine function or an
    async generator function, which covers every handler of ``grpc.aio`` servicers; a synchronous behavior is
    passed through unchanged. Successful calls carry the name in their initial and their trailing metadata.
    """

    def __init__(self, replica_name: str) -> None:
        self.replica_name = replica_name
        self._metadata: tuple[tuple[str, str], ...] = ((REPLICA_METADATA_KEY, replica_name),)

    def _wrap(self, handler: grpc.RpcMethodHandler) -> grpc.RpcMethodHandler:
        kw: dict[str, Any] = dict(
            request_deserializer=handler.request_deserializer, response_serializer=handler.response_serializer
        )
        if handler.unary_unary is not None:
            wrapped = _with_metadata(handler.unary_unary, self._metadata, False)
            return handler if wrapped is None else grpc.unary_unary_rpc_method_handler(wrapped, **kw)
        if handler.unary_stream is not None:
            wrapped = _with_metadata(handler.unary_stream, self._metadata, True)
            return handler if wrapped is None else grpc.unary_stream_rpc_method_handler(wrapped, **kw)
        if handler.stream_unary is not None:
            wrapped = _with_metadata(handler.stream_unary, self._metadata, False)
            return handler if wrapped is None else grpc.stream_unary_rpc_method_handler(wrapped, **kw)
        if handler.stream_stream is not None:
            wrapped = _with_metadata(handler.stream_stream, self._metadata, True)
            return handler if wrapped is None else grpc.stream_stream_rpc_method_handler(wrapped, **kw)
        return handler

    async def intercept_service(
        self,
        continuation: Callable[[grpc.HandlerCallDetails], Awaitable[grpc.RpcMethodHandler]],
        handler_call_details: grpc.HandlerCallDetails,
    ) -> grpc.RpcMethodHandler:
        handler = await continuation(handler_call_details)
        if handler is None:  # unknown method: grpc answers UNIMPLEMENTED itself
            return handler
        return self._wrap(handler)
