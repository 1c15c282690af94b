"""Episode store: one entry per live episode, owned by the caller's identity, reaped when idle.

All methods run on the server's event loop thread (no locking needed beyond the per-episode
``asyncio.Lock`` that serialises an episode's steps).
"""

from __future__ import annotations

import asyncio
import secrets
import time
from array import array
from collections import OrderedDict
from dataclasses import dataclass, field
from typing import Callable, Optional, TypeVar

import grpc

from atlasvla.model.policy import EpisodeSpec, PolicyState
from atlasvla_client._proto import policy_pb2

from .errors import ServiceError, not_found, permission_denied

__all__ = ["LiveEpisode", "EpisodeStore"]

_V = TypeVar("_V")


@dataclass(eq=False)
class LiveEpisode:
    """One live episode: its constants, the policy state after its last committed step, and bookkeeping."""

    episode_id: str
    owner: str  # identity that started it (token's robot id, mTLS subject, or "anonymous")
    robot_id: str  # caller's label (== owner when token auth is on)
    spec: EpisodeSpec
    state: PolicyState  # batch 1, after the last committed step
    created: float  # monotonic seconds
    last_seen: float  # monotonic seconds of the last call
    world_capacity: int = 1
    next_step: int = 0  # the step_index the next new step must carry
    last_response: Optional[policy_pb2.StepResponse] = None  # answer to step next_step - 1 (idempotent replay)
    world_tokens: int = 0  # occupied world-memory slots after the last step
    latencies_ms: array = field(default_factory=lambda: array("d"))
    resumed_at: Optional[int] = None  # next_step when resumed from a snapshot by this server, else None
    busy: int = 0  # calls in progress (the reaper never takes a busy episode)
    closed: bool = False  # ended or reaped: calls still waiting on the lock must not step it
    lock: asyncio.Lock = field(default_factory=asyncio.Lock)

    @property
    def steps(self) -> int:
        return self.next_step


class EpisodeStore:
    """Live episodes by id, a capacity cap, and a bounded memory of expired ids."""

    def __init__(
        self,
        max_episodes: int,
        idle_timeout_s: float,
        *,
        remember_expired: int = 10000,
        clock: Callable[[], float] = time.monotonic,
        on_change: Optional[Callable[["EpisodeStore"], None]] = None,
    ) -> None:
        self.max_episodes = int(max_episodes)
        self.idle_timeout_s = float(idle_timeout_s)
        self.remember_expired = int(remember_expired)
        self.clock = clock
        self.on_change = on_change
        self._episodes: dict[str, LiveEpisode] = {}
        self._expired: OrderedDict[str, float] = OrderedDict()  # id -> idle seconds at expiry
        self._ended: OrderedDict[str, None] = OrderedDict()  # ids ended by EndEpisode
        self._reserved = 0
        self.limit_reason = ""  # why max_episodes is lower than --max-episodes ("" when it is not)

    # -- capacity ------------------------------------------------------------------------------
    def __len__(self) -> int:
        return len(self._episodes)

    def __contains__(self, episode_id: str) -> bool:
        return episode_id in self._episodes

    def episodes(self) -> list[LiveEpisode]:
        return list(self._episodes.values())

    def set_limit(self, max_episodes: int, reason: str = "") -> None:
        """Hold at most ``max_episodes`` from now on; ``reason`` (e.g. the memory figures) goes into the refusals."""
        self.max_episodes = int(max_episodes)
        self.limit_reason = reason

    def reserve(self) -> None:
        """Claim a slot for an episode being created; RESOURCE_EXHAUSTED when full."""
        if len(self._episodes) + self._reserved >= self.max_episodes:
            why = f", {self.limit_reason}" if self.limit_reason else ""
            raise ServiceError(
                grpc.StatusCode.RESOURCE_EXHAUSTED,
                f"server holds its maximum of {self.max_episodes} episodes{why}; end one or retry later",
            )
        self._reserved += 1

    def release_reservation(self) -> None:
        self._reserved = max(0, self._reserved - 1)

    @staticmethod
    def new_id() -> str:
        return "ep_" + secrets.token_urlsafe(18)  # 144 random bits

    def add(self, episode: LiveEpisode) -> None:
        """Insert an episode created under a reservation (which it consumes)."""
        self.release_reservation()
        self._episodes[episode.episode_id] = episode
        self._changed()

    # -- lookup --------------------------------------------------------------------------------
    def get(self, episode_id: str, identity: str) -> LiveEpisode:
        """The live episode, touched; NOT_FOUND (saying why) or PERMISSION_DENIED otherwise."""
        if not episode_id:
            raise ServiceError(grpc.StatusCode.INVALID_ARGUMENT, "episode_id: missing")
        ep = self._episodes.get(episode_id)
        if ep is None:
            if episode_id in self._expired:
                raise not_found(
                    f"episode {episode_id} expired after idle timeout "
                    f"({self.idle_timeout_s:g} s without a call); start a new episode"
                )
            if episode_id in self._ended:
                raise not_found(f"episode {episode_id} has ended")
            raise not_found(f"episode {episode_id} not found")
        if ep.owner != identity:
            raise permission_denied(f"episode {episode_id} belongs to another robot")
        ep.last_seen = self.clock()
        return ep

    def remove(self, episode_id: str) -> Optional[LiveEpisode]:
        ep = self._episodes.pop(episode_id, None)
        if ep is not None:
            self._remember(self._ended, episode_id, None)
            self._changed()
        return ep

    # -- expiry --------------------------------------------------------------------------------
    def reap(self) -> list[LiveEpisode]:
        """Drop every idle, non-busy episode past the timeout; returns them."""
        now = self.clock()
        gone: list[LiveEpisode] = []
        for ep in list(self._episodes.values()):
            idle = now - ep.last_seen
            if ep.busy == 0 and not ep.lock.locked() and idle > self.idle_timeout_s:
                del self._episodes[ep.episode_id]
                ep.closed = True
                self._remember(self._expired, ep.episode_id, idle)
                gone.append(ep)
        if gone:
            self._changed()
        return gone

    def _remember(self, od: OrderedDict[str, _V], key: str, value: _V) -> None:
        if self.remember_expired <= 0:
            return
        od[key] = value
        od.move_to_end(key)
        while len(od) > self.remember_expired:
            od.popitem(last=False)

    # -- stats ---------------------------------------------------------------------------------
    def world_stats(self) -> tuple[float, int]:
        """(mean occupancy ratio, total occupied slots) over live episodes."""
        eps = self._episodes.values()
        if not eps:
            return 0.0, 0
        tokens = sum(e.world_tokens for e in eps)
        ratio = sum(e.world_tokens / max(1, e.world_capacity) for e in eps) / len(self._episodes)
        return float(ratio), int(tokens)

    def _changed(self) -> None:
        if self.on_change is not None:
            self.on_change(self)

    def touch_stats(self) -> None:
        self._changed()
