"""Exceptions shared by the client and the server.

``ContractError`` is raised by the wire-contract validators (``tensors``, ``images``) when a
message violates ``proto/atlasvla/v1/policy.proto``; it always names the offending field so the
server can turn it into an ``INVALID_ARGUMENT`` status with a precise message.

``PolicyError`` is raised by :class:`atlasvla_client.PolicyClient` when an RPC fails; it carries
the gRPC status code and the server's detail message.
"""

from __future__ import annotations

from typing import Any, Optional

__all__ = ["AtlasVLAClientError", "ContractError", "PolicyError", "ExecutorError"]


class AtlasVLAClientError(Exception):
    """Base class of every exception raised by ``atlasvla_client``."""


class ContractError(AtlasVLAClientError, ValueError):
    """A message field violates the wire contract.

    Attributes:
        field: dotted path of the offending field, e.g. ``"wrist_rgb.jpeg"`` or ``"proprio.ee_pose"``.
        message: human-readable reason, without the field name.
    """

    def __init__(self, field: str, message: str) -> None:
        self.field = field
        self.message = message
        super().__init__(f"{field}: {message}")

    def __reduce__(self) -> Any:  # keep picklable across processes (multiprocessing), never on the wire
        return (type(self), (self.field, self.message))


class PolicyError(AtlasVLAClientError):
    """An RPC to the policy server failed.

    Attributes:
        code: the ``grpc.StatusCode`` of the failure (``None`` if the failure was not a gRPC status).
        details: the server's message (``grpc.RpcError.details()``), or a client-side description.
        method: the RPC name, e.g. ``"Step"``.
    """

    def __init__(self, code: Any, details: str, method: str = "", cause: Optional[BaseException] = None) -> None:
        self.code = code
        self.details = details
        self.method = method
        name = getattr(code, "name", str(code))
        prefix = f"{method}: " if method else ""
        super().__init__(f"{prefix}{name}: {details}")
        if cause is not None:
            self.__cause__ = cause

    def __reduce__(self) -> Any:
        return (type(self), (self.code, self.details, self.method))


class ExecutorError(AtlasVLAClientError, LookupError):
    """The action-chunk executor was asked for an action no stored chunk covers, or given a bad chunk."""
