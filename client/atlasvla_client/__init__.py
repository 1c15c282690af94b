"""atlasvla-client: the thin client of the AtlasVLA policy service (no torch).

Public names are imported lazily on first attribute access, so ``import atlasvla_client`` costs
nothing (not even grpc) until something is used::

    from atlasvla_client import PolicyClient, ActionChunkExecutor
    from atlasvla_client._proto import policy_pb2, policy_pb2_grpc   # generated stubs

Modules: ``errors`` (ContractError, PolicyError, ExecutorError), ``tensors`` (Tensor / Matrix4x4
codecs and validators), ``images`` (Image codecs), ``contract`` (intrinsics / proprio / depth
validators), ``requests`` (StepInput, RequestBuilder), ``results`` (StepResult, EpisodeSummary),
``retry`` (RetryPolicy), ``client`` (PolicyClient, StreamSession), ``aio`` (AsyncPolicyClient),
``protocol`` (EpisodeClient: what the simulator bridge needs of a client), ``latency``
(latency_summary), ``executor`` (ActionChunkExecutor), ``cli`` (the ``atlasvla-client`` command).
"""

from __future__ import annotations

import os
from typing import Dict, List

from atlasvla_client._lazy import lazy_exports

__version__ = "0.1.0"

# gRPC's fork support (on by default on Linux) runs handlers in every forked child; a child forked while a
# channel is busy in another thread (e.g. imageio-ffmpeg's video writer, which forks with a preexec_fn, during an
# episode) then sometimes dies before it can exec (grpc/grpc#43055: EBADF on its epoll fd; 2-8 of 400 such forks
# here). This client never uses gRPC in a forked child (its LIBERO and simulator workers are spawned), so fork
# support is off unless the caller chose otherwise. gRPC reads the variable when it is first imported: this module
# runs before any atlasvla_client module imports grpc (a program that imported grpc itself first sets it itself).
os.environ.setdefault("GRPC_ENABLE_FORK_SUPPORT", "false")

_EXPORTS: Dict[str, str] = {
    # errors
    "AtlasVLAClientError": "errors",
    "ContractError": "errors",
    "PolicyError": "errors",
    "ExecutorError": "errors",
    # tensors
    "numpy_to_tensor": "tensors",
    "tensor_to_numpy": "tensors",
    "matrix_to_proto": "tensors",
    "proto_to_matrix": "tensors",
    "check_rigid": "tensors",
    # images
    "encode_image": "images",
    "decode_image": "images",
    # contract
    "intrinsics_to_proto": "contract",
    "check_intrinsics": "contract",
    "check_proprio": "contract",
    "decode_depth": "contract",
    # requests, results, retries
    "StepInput": "requests",
    "RequestBuilder": "requests",
    "StepResult": "results",
    "EpisodeSummary": "results",
    "Episode": "results",
    "parse_step_response": "results",
    "decode_world_state": "results",
    "RetryPolicy": "retry",
    # clients
    "PolicyClient": "client",
    "StreamSession": "client",
    "AsyncPolicyClient": "aio",
    "AsyncStreamSession": "aio",
    # what a controller needs of a client
    "EpisodeClient": "protocol",
    "EpisodeSession": "protocol",
    # call metadata of a fleet: the routing key sent, the replica answering
    "ROBOT_ID_METADATA_KEY": "base",
    "REPLICA_METADATA_KEY": "base",
    # latency
    "latency_summary": "latency",
    # executor
    "ActionChunkExecutor": "executor",
}

__all__: List[str] = sorted(_EXPORTS) + ["__version__"]


__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS, globals())
