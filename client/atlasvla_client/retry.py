"""Retrying calls that fail with ``UNAVAILABLE``, with capped exponential backoff and jitter.

One policy for every call of both clients (unary calls and stream steps, sync and async): an attempt
failing with ``UNAVAILABLE`` is retried up to ``retries`` times, any other ``grpc.RpcError`` (or the
last ``UNAVAILABLE``) becomes a :class:`~atlasvla_client.errors.PolicyError`. Other exceptions
(client-side ``PolicyError`` / ``ContractError``) pass through unretried.

A call that an HTTP/2 proxy resets after the response has started (a routing proxy whose replica went away
mid-stream) reaches grpc as status ``INTERNAL`` "Received RST_STREAM ..." instead of a server status; it counts
as ``UNAVAILABLE`` here, like a lost connection to the server.
"""

from __future__ import annotations

import asyncio
import random
import time
from dataclasses import dataclass
from typing import Awaitable, Callable, TypeVar

import grpc

from atlasvla_client.errors import PolicyError

__all__ = ["RetryPolicy", "rpc_error"]

T = TypeVar("T")


#: grpc's text for a stream reset by the peer (``INTERNAL`` from the transport, never from the server).
_STREAM_RESET = "RST_STREAM"


def _details(exc: grpc.RpcError) -> str:
    details = exc.details() if hasattr(exc, "details") else None
    return str(details or "")


def _code(exc: grpc.RpcError) -> object:
    """The status code of ``exc``; a stream reset by a proxy (see the module docstring) is ``UNAVAILABLE``."""
    code = exc.code() if hasattr(exc, "code") else None
    if code == grpc.StatusCode.INTERNAL and _STREAM_RESET in _details(exc):
        return grpc.StatusCode.UNAVAILABLE
    return code


def rpc_error(exc: grpc.RpcError, method: str) -> PolicyError:
    """The :class:`PolicyError` of a failed call: its status code and the server's message."""
    return PolicyError(_code(exc), _details(exc) or str(exc), method, cause=exc)


@dataclass(frozen=True)
class RetryPolicy:
    """``retries`` extra attempts on ``UNAVAILABLE``; before attempt ``k + 1`` it waits
    ``min(backoff_max_s, backoff_initial_s * 2**k)`` seconds times a 50-100 % jitter."""

    retries: int = 3
    backoff_initial_s: float = 0.05
    backoff_max_s: float = 2.0

    def __post_init__(self) -> None:
        if self.retries < 0:
            raise ValueError(f"retries must be >= 0, got {self.retries}")

    def delay(self, attempt: int) -> float:
        """Seconds to wait after failed attempt number ``attempt`` (0-based)."""
        base = min(self.backoff_max_s, self.backoff_initial_s * (2.0**attempt))
        return base * random.uniform(0.5, 1.0)

    def _retryable(self, exc: grpc.RpcError, attempt: int) -> bool:
        return _code(exc) == grpc.StatusCode.UNAVAILABLE and attempt < self.retries

    def call(self, attempt_fn: Callable[[], T], method: str) -> T:
        """Run ``attempt_fn`` until it returns, retrying ``UNAVAILABLE`` (blocking sleeps)."""
        attempt = 0
        while True:
            try:
                return attempt_fn()
            except grpc.RpcError as exc:
                if not self._retryable(exc, attempt):
                    raise rpc_error(exc, method) from exc
            time.sleep(self.delay(attempt))
            attempt += 1

    async def call_async(self, attempt_fn: Callable[[], Awaitable[T]], method: str) -> T:
        """:meth:`call` for coroutines (``asyncio.sleep`` between attempts)."""
        attempt = 0
        while True:
            try:
                return await attempt_fn()
            except grpc.RpcError as exc:
                if not self._retryable(exc, attempt):
                    raise rpc_error(exc, method) from exc
            await asyncio.sleep(self.delay(attempt))
            attempt += 1
