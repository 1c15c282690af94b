"""The inference worker without sockets, with the real tiny policy: batching across episodes, memory-only
steps grouped apart from sampling steps, and failures reaching exactly the callers they belong to."""

from __future__ import annotations

import asyncio
import threading
from dataclasses import fields
from typing import Any, Awaitable, Callable, Sequence

import numpy as np
import pytest
import torch

from atlasvla.model.policy import EpisodeSpec, Observation
from atlasvla.server.batcher import Batcher, BatcherStopped, InferenceResult

from .server_helpers import H, W, depth_map, ee_pose, frame


def spec(seed: int) -> EpisodeSpec:
    h2c = np.eye(4)
    h2c[:3, 3] = [0.0, 0.05, 0.04]
    return EpisodeSpec(
        instruction=f"task {seed}: put the red cube in the bowl",
        fx=60.0,
        fy=60.0,
        cx=W / 2,
        cy=H / 2,
        width=W,
        height=H,
        hand_to_camera=h2c,
        seed=seed,
    )


def observation(seed: int, step: int) -> Observation:
    return Observation(
        rgb=frame(seed, step), ee_pose=ee_pose(step), gripper=0.0, step=step, depth=depth_map(seed, step)
    )


def run(policy, body: Callable[[Batcher], Awaitable[Any]], start: bool = True, **kw: Any) -> Any:
    """``await body(batcher)`` on a fresh event loop; the worker is stopped afterwards."""

    async def main() -> Any:
        batcher = Batcher(lambda: policy, **{"max_batch": 8, "max_wait_ms": 0.0, "threads": 1, **kw})
        if start:
            batcher.start()
        try:
            return await body(batcher)
        finally:
            if not batcher.started:
                batcher.start()  # so that stop() finds a worker to end
            await asyncio.get_running_loop().run_in_executor(None, batcher.stop)

    return asyncio.run(main())


async def queued_then_started(batcher: Batcher, steps: Sequence[Awaitable[InferenceResult]]) -> list[Any]:
    """Queue every step before the worker starts, so the worker finds them all waiting (one gathered batch)."""
    tasks = [asyncio.ensure_future(s) for s in steps]
    await asyncio.sleep(0)  # each task runs up to its wait on the worker
    batcher.start()
    return await asyncio.gather(*tasks, return_exceptions=True)


def test_steps_of_several_episodes_are_batched_and_match_stepping_alone(policy):
    seeds = (1, 2, 3)
    states = [policy.new_state([spec(s)]) for s in seeds]

    async def alone(batcher: Batcher) -> list[InferenceResult]:
        return [await batcher.step(st, observation(s, 0), key=f"ep{s}") for st, s in zip(states, seeds)]

    async def together(batcher: Batcher) -> list[Any]:
        return await queued_then_started(
            batcher, [batcher.step(st, observation(s, 0), key=f"ep{s}") for st, s in zip(states, seeds)]
        )

    ref = run(policy, alone)
    got = run(policy, together, start=False, max_wait_ms=50.0)
    assert [r.batch_size for r in ref] == [1, 1, 1]
    assert [r.batch_size for r in got] == [3, 3, 3]
    for a, b in zip(got, ref):
        assert a.actions.shape == (policy.config.chunk_len, policy.config.action_dim)
        np.testing.assert_allclose(a.actions, b.actions, atol=1e-4, rtol=1e-4)
        assert a.state.batch_size == 1 and a.world_tokens == b.world_tokens and a.ego_entries == b.ego_entries
        assert a.model_s > 0 and a.queue_s >= 0


def test_max_batch_one_steps_each_alone(policy):
    states = [policy.new_state([spec(s)]) for s in (1, 2)]

    async def body(batcher: Batcher) -> list[Any]:
        return await queued_then_started(
            batcher, [batcher.step(st, observation(1, 0), key=f"ep{i}") for i, st in enumerate(states)]
        )

    assert [r.batch_size for r in run(policy, body, start=False, max_batch=1)] == [1, 1]


def test_memory_only_and_sampling_steps_share_one_batch_and_update_memory_alike(policy):
    """Two sampling and two memory-only steps of the same two episodes, all queued together: they run in one
    policy.step of 4, only the sampling ones get a chunk (the same chunk as stepping alone), and a memory-only
    step leaves exactly the memories its sampling twin leaves."""
    seeds = (4, 5)
    states = [policy.new_state([spec(s)]) for s in seeds]

    async def body(batcher: Batcher) -> list[Any]:
        steps = [
            batcher.step(states[k], observation(seeds[k], 0), key=f"ep{k}-{sample}", sample=sample)
            for k in (0, 1)
            for sample in (True, False)
        ]
        return await queued_then_started(batcher, steps)

    full_a, mem_a, full_b, mem_b = run(policy, body, start=False, max_wait_ms=50.0)
    for k, (full, mem) in enumerate(((full_a, mem_a), (full_b, mem_b))):
        assert full.batch_size == 4 and mem.batch_size == 4
        alone = policy.step(states[k], [observation(seeds[k], 0)]).actions[0]
        np.testing.assert_allclose(full.actions, alone, atol=1e-4, rtol=1e-4)
        assert full.actions.shape == (policy.config.chunk_len, policy.config.action_dim)
        assert mem.actions.shape == (0, policy.config.action_dim)
        assert (mem.world_tokens, mem.world_anchored, mem.ego_entries) == (
            full.world_tokens,
            full.world_anchored,
            full.ego_entries,
        )
        for part in ("world", "ego"):
            a, b = getattr(mem.state.memory, part), getattr(full.state.memory, part)
            for f in fields(a):
                assert torch.equal(getattr(a, f.name), getattr(b, f.name)), (part, f.name)


def test_memory_only_steps_are_answered_before_the_chunks_of_their_batch_are_sampled(policy):
    seeds = (11, 12, 13)
    states = [policy.new_state([spec(s)]) for s in seeds]
    order: list[str] = []

    async def body(batcher: Batcher) -> list[Any]:
        async def step(k: int, sample: bool) -> InferenceResult:
            res = await batcher.step(states[k], observation(seeds[k], 0), key=f"ep{k}", sample=sample)
            order.append("full" if sample else "memory")
            return res

        return await queued_then_started(batcher, [step(0, True), step(1, False), step(2, False)])

    full, mem_a, mem_b = run(policy, body, start=False, max_wait_ms=50.0)
    assert full.batch_size == mem_a.batch_size == mem_b.batch_size == 3
    assert order == ["memory", "memory", "full"]
    assert mem_a.model_s < full.model_s and mem_b.model_s < full.model_s  # their time ends at the memory update
    alone = policy.step(states[0], [observation(seeds[0], 0)]).actions[0]
    np.testing.assert_allclose(full.actions, alone, atol=1e-4, rtol=1e-4)
    for k, mem in ((1, mem_a), (2, mem_b)):
        ref = policy.step(states[k], [observation(seeds[k], 0)], sample=False).state
        for part in ("world", "ego"):
            a, b = getattr(mem.state.memory, part), getattr(ref.memory, part)
            for f in fields(a):
                torch.testing.assert_close(getattr(a, f.name), getattr(b, f.name), atol=1e-5, rtol=1e-5)


def test_a_failing_step_fails_only_its_own_caller(policy):
    states = [policy.new_state([spec(s)]) for s in (6, 7, 8)]
    broken = Observation(rgb=frame(7, 0), ee_pose=np.eye(3), gripper=0.0, step=0)  # not a 4x4 pose

    async def body(batcher: Batcher) -> list[Any]:
        obs = [observation(6, 0), broken, observation(8, 0)]
        return await queued_then_started(
            batcher, [batcher.step(st, o, key=f"ep{i}") for i, (st, o) in enumerate(zip(states, obs))]
        )

    good_a, bad, good_b = run(policy, body, start=False, max_wait_ms=50.0)
    assert isinstance(bad, Exception) and not isinstance(bad, BatcherStopped)
    assert isinstance(good_a, InferenceResult) and isinstance(good_b, InferenceResult)
    assert good_a.batch_size == good_b.batch_size == 1  # re-run one by one after the batch failed


def test_calls_run_on_the_worker_and_raise_to_the_caller(policy):
    async def body(batcher: Batcher) -> None:
        assert await batcher.call(lambda p: p.config.chunk_len) == policy.config.chunk_len

        def broken(p: Any) -> None:
            raise KeyError("no such thing")

        with pytest.raises(KeyError):
            await batcher.call(broken)
        state = await batcher.call(lambda p: p.new_state([spec(9)]))  # the worker goes on
        assert (await batcher.step(state, observation(9, 0), key="ep9")).batch_size == 1

    run(policy, body)


def test_a_policy_that_fails_to_load_stops_every_caller(policy):
    async def main() -> None:
        def loader() -> Any:
            raise FileNotFoundError("no checkpoint here")

        batcher = Batcher(loader, threads=1)
        batcher.start()
        with pytest.raises(FileNotFoundError):
            await batcher.wait_loaded()
        with pytest.raises(BatcherStopped):
            await batcher.call(lambda p: p.config)
        with pytest.raises(BatcherStopped):
            await batcher.step(policy.new_state([spec(10)]), observation(10, 0), key="ep10")
        await asyncio.get_running_loop().run_in_executor(None, batcher.stop)

    asyncio.run(main())


def test_stop_finishes_queued_steps_then_refuses_more(policy):
    state = policy.new_state([spec(11)])

    async def main() -> None:
        batcher = Batcher(lambda: policy, threads=1)
        pending = asyncio.ensure_future(batcher.step(state, observation(11, 0), key="ep11"))
        await asyncio.sleep(0)
        batcher.start()
        await asyncio.get_running_loop().run_in_executor(None, batcher.stop)
        assert (await pending).batch_size == 1  # queued before the stop: served
        with pytest.raises(BatcherStopped):
            await batcher.step(state, observation(11, 1), key="ep11")

    asyncio.run(main())


def test_two_workers_split_the_episodes_and_each_gets_the_actions_it_gets_alone(policy):
    """With two inference workers four episodes get two homes each, both workers run batches (of their own
    episodes only), and every episode's chunk and memories are those of stepping it alone; ending an episode
    frees its place, so the next new episode goes to that worker."""
    seeds = (11, 12, 13, 14)
    states = [policy.new_state([spec(s)]) for s in seeds]
    ran_on: dict[str, set[str]] = {}

    async def body(batcher: Batcher) -> tuple[list[Any], list[int], int]:
        batcher.on_batch = lambda n, s: ran_on.setdefault(threading.current_thread().name, set()).add(str(n))
        results: list[Any] = []
        current = list(states)
        for step in range(2):  # two steps each, so the homes stay put across steps
            results = await asyncio.gather(
                *(batcher.step(st, observation(s, step), key=f"ep{s}") for st, s in zip(current, seeds))
            )
            current = [r.state for r in results]
        homes = [batcher.home_of(f"ep{s}") for s in seeds]
        batcher.forget(f"ep{seeds[1]}")
        return results, homes, batcher.home_of("new-episode")

    got, homes, new_home = run(policy, body, workers=2)
    assert sorted(homes) == [0, 0, 1, 1]
    assert new_home == homes[1]  # the worker that lost an episode has the fewest
    assert set(ran_on) == {"atlasvla-inference", "atlasvla-inference-1"}
    for r, st, s in zip(got, states, seeds):
        ref_state = policy.step(st, [observation(s, 0)]).state
        alone = policy.step(ref_state, [observation(s, 1)])
        np.testing.assert_allclose(r.actions, alone.actions[0], atol=1e-4, rtol=1e-4)
        assert r.world_tokens == int(alone.world_tokens[0]) and r.ego_entries == int(alone.ego_entries[0])
        assert r.batch_size <= 2  # a worker batches only its own two episodes


def test_a_failed_load_fails_the_steps_of_every_worker(policy):
    def loader() -> Any:
        raise RuntimeError("no weights here")

    async def body(batcher: Batcher) -> list[Any]:
        batcher.start()
        with pytest.raises(RuntimeError, match="no weights"):
            await batcher.wait_loaded()
        st = policy.new_state([spec(1)])
        return await asyncio.gather(
            *(batcher.step(st, observation(1, 0), key=f"ep{i}") for i in range(4)), return_exceptions=True
        )

    async def main() -> list[Any]:
        batcher = Batcher(loader, threads=1, workers=2)
        try:
            return await body(batcher)
        finally:
            await asyncio.get_running_loop().run_in_executor(None, batcher.stop)

    out = asyncio.run(main())
    assert all(isinstance(e, BatcherStopped) for e in out), out
