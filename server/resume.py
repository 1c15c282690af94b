"""Episodes that survive a restart: the snapshot store of a state folder with its metrics, resuming every
snapshot found at start (refusing the bad ones, which are set aside with the reason), and writing every live
episode's snapshot at drain. The snapshot format itself is :mod:`.snapshots`; :mod:`.lifecycle` calls these."""

from __future__ import annotations

import asyncio
import logging
import time
from pathlib import Path

from .batcher import Batcher
from .episode_store import EpisodeStore, LiveEpisode
from .errors import ServiceError
from .metrics import ServiceMetrics
from .servicer import ServedModel
from .snapshots import LoadedSnapshot, SnapshotRejected, SnapshotStore, read_snapshot, rebuild_state

__all__ = ["resume_episodes", "snapshot_store", "write_snapshots"]

log = logging.getLogger("atlasvla.server")


def snapshot_store(directory: str, checkpoint_id: str, store: EpisodeStore, metrics: ServiceMetrics) -> SnapshotStore:
    """The snapshots of ``directory`` for ``checkpoint_id``, counting writes and failures in ``metrics``."""

    def written(size: int, seconds: float) -> None:
        metrics.snapshots_written.inc()
        metrics.snapshot_write.observe(seconds)

    return SnapshotStore(
        directory, checkpoint_id, clock=store.clock, on_written=written, on_failed=metrics.snapshot_failures.inc
    )


async def resume_episodes(
    snaps: SnapshotStore, store: EpisodeStore, batcher: Batcher, metrics: ServiceMetrics, model: ServedModel
) -> int:
    """Load every snapshot of ``snaps`` into ``store`` (refusing the bad ones); the number resumed. Runs before
    the servicer has the model: no call sees half of it."""
    loop = asyncio.get_running_loop()
    t0 = time.perf_counter()
    resumed = 0
    try:
        paths = await loop.run_in_executor(None, snaps.manifests)
    except OSError as exc:
        log.error("cannot list snapshots in %s: %s; starting without them", snaps.directory, exc)
        paths = []
    for path in paths:
        try:
            await _resume_one(path, snaps, store, batcher, metrics, model)
        except Exception as exc:
            reason = str(exc) if isinstance(exc, SnapshotRejected) else f"{exc.__class__.__name__}: {exc}"
            await loop.run_in_executor(None, snaps.reject, path, reason)
            metrics.snapshots_rejected.inc()
            continue
        resumed += 1
    await loop.run_in_executor(None, snaps.remove_strays)
    if paths:
        log.info(
            "resumed %d of %d snapshotted episode(s) from %s in %.2f s",
            resumed,
            len(paths),
            snaps.directory,
            time.perf_counter() - t0,
        )
    return resumed


async def _resume_one(
    path: Path,
    snaps: SnapshotStore,
    store: EpisodeStore,
    batcher: Batcher,
    metrics: ServiceMetrics,
    model: ServedModel,
) -> None:
    loop = asyncio.get_running_loop()
    snap: LoadedSnapshot = await loop.run_in_executor(None, read_snapshot, path, snaps.checkpoint_id)
    if snap.episode_id in store:
        raise SnapshotRejected(f"episode {snap.episode_id} is already live")
    try:
        store.reserve()
    except ServiceError:
        why = store.limit_reason or "--max-episodes"
        raise SnapshotRejected(
            f"the server already holds its maximum of {store.max_episodes} episodes ({why})"
        ) from None
    try:
        state = await batcher.call(lambda p: rebuild_state(p.new_state([snap.spec]), snap.state_tensors))
    except BaseException:
        store.release_reservation()
        raise
    now = store.clock()
    ep = LiveEpisode(
        episode_id=snap.episode_id,
        owner=snap.owner,
        robot_id=snap.robot_id,
        spec=snap.spec,
        state=state,
        created=now - snap.age_s,
        last_seen=now,  # the idle clock restarts at resume
        world_capacity=model.world_capacity,
        next_step=snap.next_step,
        last_response=snap.last_response,
        world_tokens=snap.world_tokens,
        latencies_ms=snap.latencies_ms,
        resumed_at=snap.next_step,
    )
    store.add(ep)
    metrics.episodes_resumed.inc()
    log.info("episode %s of %s resumed from its snapshot: next step_index %d", ep.episode_id, ep.robot_id, ep.next_step)


async def write_snapshots(snaps: SnapshotStore, store: EpisodeStore, wait_s: float) -> None:
    """Drain: every live episode's snapshot, after its in-flight step (waiting up to ``wait_s`` each)."""
    t0 = time.perf_counter()
    episodes = store.episodes()
    for ep in episodes:
        try:
            await asyncio.wait_for(ep.lock.acquire(), wait_s)
        except asyncio.TimeoutError:
            log.warning(
                "episode %s still has a step in progress; snapshotting its last committed step %d",
                ep.episode_id,
                ep.next_step - 1,
            )
            snaps.save(ep)
            continue
        try:
            snaps.save(ep)
        finally:
            ep.lock.release()
    await snaps.close()
    if episodes:
        log.info(
            "wrote %d episode snapshot(s) to %s in %.2f s", len(episodes), snaps.directory, time.perf_counter() - t0
        )
