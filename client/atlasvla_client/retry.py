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
from typing import Awaitable, Callable, Optional, TypeVar

import grpc

from atlasvla_client.errors import PolicyError

__all__ = ["RetryPolicy", "deadline_hint", "rpc_error"]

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


def deadline_hint(timeout_s: float) -> str:
    """What a DEADLINE_EXCEEDED message adds: the deadline used and how to raise it."""
    return (
        f"the client's deadline was timeout_s={timeout_s:g} s; a model whose step takes longer (the paper preset on "
        "a CPU: tens of seconds to minutes) needs a larger one: PolicyClient(..., timeout_s=...), "
        "atlasvla-client --timeout ..."
    )


def rpc_error(exc: grpc.RpcError, method: str, timeout_s: Optional[float] = None) -> PolicyError:
    """The :class:`PolicyError` of a failed call: its status code and the server's message; for a call that ran
    past its deadline ``timeout_s``, which deadline that was and how to raise it."""
    code = _code(exc)
    details = _details(exc) or str(exc)
    if code == grpc.StatusCode.DEADLINE_EXCEEDED and timeout_s is not None:
        details = f"{details} ({deadline_hint(timeout_s)})"
    return PolicyError(code, details, method, cause=exc)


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

    def call(self, attempt_fn: Callable[[], T], method: str, timeout_s: Optional[float] = None) -> T:
        """Run ``attempt_fn`` until it returns, retrying ``UNAVAILABLE`` (blocking sleeps); ``timeout_s``: the
        attempts' deadline, named in a DEADLINE_EXCEEDED error."""
        attempt = 0
        while True:
            try:
                return attempt_fn()
            except grpc.RpcError as exc:
                if not self._retryable(exc, attempt):
                    raise rpc_error(exc, method, timeout_s) from exc
            time.sleep(self.delay(attempt))
            attempt += 1

    async def call_async(
        self, attempt_fn: Callable[[], Awaitable[T]], method: str, timeout_s: Optional[float] = None
    ) -> T:
        """:meth:`call` for coroutines (``asyncio.sleep`` between attempts)."""
        attempt = 0
        while True:
            try:
                return await attempt_fn()
            except grpc.RpcError as exc:
                if not self._retryable(exc, attempt):
                    raise rpc_error(exc, method, timeout_s) from exc
            await asyncio.sleep(self.delay(attempt))
            attempt += 1
