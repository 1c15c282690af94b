"""The inference worker without sockets, with the real tiny policy: batching across episodes, memory-only
steps grouped apart from sampling steps, and failures reaching exactly the callers they belong to."""

from __future__ import annotations

import asyncio
from dataclasses import fields
from typing import Any, Awaitable, Callable, Sequence

import numpy as np
import pytest
import torch

from atlasvla.model.policy import EpisodeSpec, Observation
from atlasvla.server.batcher import Batcher, BatcherStopped, StepResult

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
            if batcher._thread is None:
                batcher.start()  # so that stop() finds a worker to end
            await asyncio.get_running_loop().run_in_executor(None, batcher.stop)

    return asyncio.run(main())


async def queued_then_started(batcher: Batcher, steps: Sequence[Awaitable[StepResult]]) -> list[Any]:
    """Queue every step before the worker starts, so the worker finds them all waiting (one gathered batch)."""
    tasks = [asyncio.ensure_future(s) for s in steps]
    await asyncio.sleep(0)  # each task runs up to its wait on the worker
    batcher.start()
    return await asyncio.gather(*tasks, return_exceptions=True)


def test_steps_of_several_episodes_are_batched_and_match_stepping_alone(policy):
    seeds = (1, 2, 3)
    states = [policy.new_state([spec(s)]) for s in seeds]

    async def alone(batcher: Batcher) -> list[StepResult]:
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
    assert isinstance(good_a, StepResult) and isinstance(good_b, StepResult)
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
