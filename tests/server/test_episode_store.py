"""The episode store without sockets: capacity and reservations, ownership, and idle reaping on an injected clock."""

from __future__ import annotations

import asyncio

import grpc
import numpy as np
import pytest

from atlasvla.server.episode_store import EpisodeStore, LiveEpisode
from atlasvla.server.errors import ServiceError


class Clock:
    """A monotonic clock the test moves by hand."""

    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


@pytest.fixture(scope="module")
def spec_and_state(policy):
    from atlasvla.model.policy import EpisodeSpec

    spec = EpisodeSpec(
        instruction="put the cube in the bowl",
        fx=60.0,
        fy=60.0,
        cx=32.0,
        cy=24.0,
        width=64,
        height=48,
        hand_to_camera=np.eye(4),
        seed=0,
    )
    return spec, policy.new_state([spec])


@pytest.fixture
def new_episode(spec_and_state):
    spec, state = spec_and_state

    def make(store: EpisodeStore, owner: str = "robot-a", world_tokens: int = 0) -> LiveEpisode:
        store.reserve()
        now = store.clock()
        ep = LiveEpisode(
            episode_id=store.new_id(),
            owner=owner,
            robot_id=owner,
            spec=spec,
            state=state,
            created=now,
            last_seen=now,
            world_capacity=10,
            world_tokens=world_tokens,
        )
        store.add(ep)
        return ep

    return make


def status(exc_info: pytest.ExceptionInfo[ServiceError]) -> tuple[grpc.StatusCode, str]:
    return exc_info.value.code, exc_info.value.message


def test_capacity_counts_live_episodes_and_reservations(new_episode):
    store = EpisodeStore(2, 60.0, clock=Clock())
    a = new_episode(store)
    store.reserve()  # an episode being created holds its slot
    with pytest.raises(ServiceError) as ei:
        store.reserve()
    code, msg = status(ei)
    assert code == grpc.StatusCode.RESOURCE_EXHAUSTED and "maximum of 2" in msg
    store.release_reservation()  # its creation failed
    b = new_episode(store)
    assert len(store) == 2 and a.episode_id in store and b.episode_id in store
    assert {e.episode_id for e in store.episodes()} == {a.episode_id, b.episode_id}
    with pytest.raises(ServiceError):
        store.reserve()
    removed, again = store.remove(a.episode_id), store.remove(a.episode_id)
    assert removed is a and again is None
    new_episode(store)  # the freed slot
    assert len(store) == 2


def test_ids_are_unique_and_unguessable():
    ids = {EpisodeStore.new_id() for _ in range(1000)}
    assert len(ids) == 1000 and all(i.startswith("ep_") and len(i) >= 27 for i in ids)


def test_ownership_and_lookup_errors(new_episode):
    clock = Clock()
    store = EpisodeStore(4, 60.0, clock=clock)
    ep = new_episode(store, owner="robot-a")
    clock.now = 5.0
    assert store.get(ep.episode_id, "robot-a") is ep
    assert ep.last_seen == 5.0  # a lookup touches the episode
    with pytest.raises(ServiceError) as ei:
        store.get(ep.episode_id, "robot-b")
    assert status(ei) == (grpc.StatusCode.PERMISSION_DENIED, f"episode {ep.episode_id} belongs to another robot")
    with pytest.raises(ServiceError) as ei:
        store.get("", "robot-a")
    assert status(ei) == (grpc.StatusCode.INVALID_ARGUMENT, "episode_id: missing")
    with pytest.raises(ServiceError) as ei:
        store.get("ep_nope", "robot-a")
    assert status(ei) == (grpc.StatusCode.NOT_FOUND, "episode ep_nope not found")
    store.remove(ep.episode_id)
    with pytest.raises(ServiceError) as ei:
        store.get(ep.episode_id, "robot-a")
    assert status(ei) == (grpc.StatusCode.NOT_FOUND, f"episode {ep.episode_id} has ended")


def test_reaping_with_an_injected_clock(new_episode):
    clock = Clock()
    changes = []
    store = EpisodeStore(8, 10.0, clock=clock, on_change=lambda s: changes.append(len(s)))
    idle = new_episode(store)
    active = new_episode(store)
    busy = new_episode(store)
    busy.busy = 1  # a call is in progress
    clock.now = 6.0
    store.get(active.episode_id, "robot-a")
    clock.now = 10.0
    assert store.reap() == []  # exactly at the timeout: not yet
    clock.now = 10.5
    assert store.reap() == [idle]
    assert idle.closed and idle.episode_id not in store and busy.episode_id in store
    with pytest.raises(ServiceError) as ei:
        store.get(idle.episode_id, "robot-a")
    code, msg = status(ei)
    assert code == grpc.StatusCode.NOT_FOUND and "expired after idle timeout (10 s without a call)" in msg
    clock.now = 17.0
    assert store.reap() == [active]
    busy.busy = 0
    clock.now = 100.0
    assert store.reap() == [busy]
    assert len(store) == 0 and changes[-1] == 0


def test_an_episode_whose_lock_is_held_is_not_reaped(new_episode):
    clock = Clock()
    store = EpisodeStore(2, 1.0, clock=clock)
    ep = new_episode(store)

    async def main() -> None:
        async with ep.lock:  # a call holds the episode
            clock.now = 5.0
            assert store.reap() == []
        assert store.reap() == [ep]

    asyncio.run(main())


def test_expired_ids_are_remembered_up_to_a_bound(new_episode):
    clock = Clock()
    store = EpisodeStore(4, 1.0, clock=clock, remember_expired=1)
    first, second = new_episode(store), new_episode(store)
    clock.now = 2.0
    assert {e.episode_id for e in store.reap()} == {first.episode_id, second.episode_id}
    messages = []
    for ep in (first, second):
        with pytest.raises(ServiceError) as ei:
            store.get(ep.episode_id, "robot-a")
        messages.append(ei.value.message)
    assert sorted("expired" in m for m in messages) == [False, True]  # only the latest one is remembered


def test_world_stats(new_episode):
    store = EpisodeStore(4, 60.0, clock=Clock())
    assert store.world_stats() == (0.0, 0)
    new_episode(store, world_tokens=2)
    new_episode(store, world_tokens=6)
    ratio, tokens = store.world_stats()
    assert tokens == 8 and ratio == pytest.approx((0.2 + 0.6) / 2)
