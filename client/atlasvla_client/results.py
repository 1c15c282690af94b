"""Decoded responses of ``atlasvla.v1.PolicyService``: :class:`StepResult`, :class:`EpisodeSummary`,
the :class:`Episode` handle and the ``WorldState`` decoder, shared by the sync and the async client."""

from __future__ import annotations

from dataclasses import dataclass
from dataclasses import field as dc_field
from typing import Any, Dict, Optional

import numpy as np

from atlasvla_client._proto import policy_pb2
from atlasvla_client.errors import ContractError
from atlasvla_client.latency import LATENCY_KEYS
from atlasvla_client.tensors import tensor_to_numpy

__all__ = [
    "StepResult",
    "EpisodeSummary",
    "Episode",
    "parse_step_response",
    "parse_end_response",
    "decode_world_state",
]


@dataclass(frozen=True)
class StepResult:
    """One decoded ``StepResponse``.

    Attributes:
        episode_id: the episode.
        step_index: the environment step of the request.
        actions: float32 ``[N, D]`` (N = chunk length, D = action dims in
            ``ServerInfo.action_space.dimension_names`` order; gripper exactly 0 or 1); empty
            (``[0, 0]``) for a memory-only step.
        action_steps: int64 ``[N]``, the environment step each action is for
            (``step_index .. step_index + N - 1``).
        timing: server timing, ``queue_ms, preprocess_ms, model_ms, total_ms`` (milliseconds) and
            ``batch_size``.
        memory: ``world_tokens, world_capacity, world_anchored, ego_entries, ego_capacity``.
        replayed: the server replayed its stored answer to a retried ``step_index``.
        round_trip_ms: client-measured wall time of the call including retries, milliseconds
            (NaN when decoded outside a call).
        raw: the response message.
    """

    episode_id: str
    step_index: int
    actions: np.ndarray
    action_steps: np.ndarray
    timing: Dict[str, float]
    memory: Dict[str, int]
    replayed: bool
    round_trip_ms: float
    raw: policy_pb2.StepResponse = dc_field(repr=False)


@dataclass(frozen=True)
class EpisodeSummary:
    """A decoded ``EndEpisodeResponse``: steps taken, wall duration (s), server-side step latency
    percentiles (``p50_ms, p90_ms, p99_ms, mean_ms, max_ms``) and the reported success (or None)."""

    episode_id: str
    steps: int
    duration_s: float
    latency: Dict[str, float]
    success: Optional[bool]
    raw: policy_pb2.EndEpisodeResponse = dc_field(repr=False)


@dataclass(frozen=True)
class Episode:
    """Handle of a started episode. The methods delegate to the client that started it (for an
    :class:`AsyncPolicyClient` they return awaitables)."""

    episode_id: str
    server: policy_pb2.ServerInfo = dc_field(repr=False)
    idle_timeout_s: float
    client: Any = dc_field(repr=False, compare=False)
    raw: policy_pb2.StartEpisodeResponse = dc_field(repr=False, compare=False)

    def step(self, *args: Any, **kwargs: Any) -> Any:
        """``client.step(self.episode_id, ...)``: a :class:`~atlasvla_client.requests.StepInput` or its fields."""
        return self.client.step(self.episode_id, *args, **kwargs)

    def observe(self, *args: Any, **kwargs: Any) -> Any:
        """``client.observe(self.episode_id, ...)``: a memory-only step (no actions in the result)."""
        return self.client.observe(self.episode_id, *args, **kwargs)

    def stream(self) -> Any:
        """``client.stream(self.episode_id)``."""
        return self.client.stream(self.episode_id)

    def end(self, success: Optional[bool] = None) -> Any:
        """``client.end_episode(self.episode_id, success)``."""
        return self.client.end_episode(self.episode_id, success)

    def world_state(self) -> Any:
        """``client.world_state(self.episode_id)``."""
        return self.client.world_state(self.episode_id)


def parse_step_response(
    resp: policy_pb2.StepResponse, *, round_trip_ms: float = float("nan"), strict: bool = True
) -> StepResult:
    """Decode a ``StepResponse``; with ``strict`` check that every action has the same number of
    values and that ``actions[i].step_index == step_index + i`` (``ContractError`` otherwise)."""
    n = len(resp.actions)
    dims = len(resp.actions[0].values) if n else 0
    steps = np.fromiter((a.step_index for a in resp.actions), dtype=np.int64, count=n)
    if strict:
        for i, a in enumerate(resp.actions):
            if len(a.values) != dims:
                raise ContractError(f"actions[{i}].values", f"has {len(a.values)} values, actions[0] has {dims}")
        expected = resp.step_index + np.arange(n, dtype=np.int64)
        bad = np.nonzero(steps != expected)[0]
        if bad.size:
            i = int(bad[0])
            raise ContractError(f"actions[{i}].step_index", f"is {int(steps[i])}, expected {int(expected[i])}")
    actions = np.array([list(a.values) for a in resp.actions], dtype=np.float32).reshape(n, dims)
    t = resp.timing
    m = resp.memory
    return StepResult(
        episode_id=resp.episode_id,
        step_index=int(resp.step_index),
        actions=actions,
        action_steps=steps,
        timing={
            "queue_ms": t.queue_ms,
            "preprocess_ms": t.preprocess_ms,
            "model_ms": t.model_ms,
            "total_ms": t.total_ms,
            "batch_size": int(t.batch_size),
        },
        memory={
            "world_tokens": int(m.world_tokens),
            "world_capacity": int(m.world_capacity),
            "world_anchored": int(m.world_anchored),
            "ego_entries": int(m.ego_entries),
            "ego_capacity": int(m.ego_capacity),
        },
        replayed=bool(resp.replayed),
        round_trip_ms=round_trip_ms,
        raw=resp,
    )


def parse_end_response(resp: policy_pb2.EndEpisodeResponse) -> EpisodeSummary:
    """Decode an ``EndEpisodeResponse``."""
    return EpisodeSummary(
        episode_id=resp.episode_id,
        steps=int(resp.steps),
        duration_s=resp.duration_s,
        latency={k: float(getattr(resp.latency, k)) for k in LATENCY_KEYS},
        success=resp.success if resp.HasField("success") else None,
        raw=resp,
    )


def decode_world_state(ws: policy_pb2.WorldState) -> Dict[str, Any]:
    """Decode a ``WorldState`` into a dict of numpy arrays (all metres, base frame).

    Keys: ``episode_id, voxel_size (m), step_index, capacity``, ``centers`` float32 [M, 3],
    ``weights`` float32 [M], ``last_seen`` int64 [M], ``anchored`` uint8 [M], ``centroids``
    float32 [M, 3] (``None`` if the server did not send it). Raises ``ContractError`` on malformed
    or inconsistent tensors.
    """
    centers = tensor_to_numpy(
        ws.centers, field="centers", allowed_dtypes=("DTYPE_FLOAT32",), shape=(None, 3), copy=True
    )
    m = centers.shape[0]
    out: Dict[str, Any] = {
        "episode_id": ws.episode_id,
        "voxel_size": ws.voxel_size,
        "step_index": int(ws.step_index),
        "capacity": int(ws.capacity),
        "centers": centers,
        "weights": tensor_to_numpy(
            ws.weights, field="weights", allowed_dtypes=("DTYPE_FLOAT32",), shape=(m,), copy=True
        ),
        "last_seen": tensor_to_numpy(
            ws.last_seen, field="last_seen", allowed_dtypes=("DTYPE_INT64",), shape=(m,), copy=True
        ),
        "anchored": tensor_to_numpy(
            ws.anchored, field="anchored", allowed_dtypes=("DTYPE_UINT8",), shape=(m,), copy=True
        ),
        "centroids": None,
    }
    if ws.HasField("centroids"):
        out["centroids"] = tensor_to_numpy(
            ws.centroids, field="centroids", allowed_dtypes=("DTYPE_FLOAT32",), shape=(m, 3), copy=True
        )
    return out
