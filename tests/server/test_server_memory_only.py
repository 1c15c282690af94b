"""Memory-only steps (StepRequest.memory_only) over a real loopback server with the real tiny policy: both
memories are updated exactly as a full step updates them, no actions come back, replay and metrics work as
for a full step, and a full step batched with a memory-only one gets the actions it gets alone."""

from __future__ import annotations

import threading
import time
from dataclasses import fields

import numpy as np
import torch

from atlasvla_client._proto import policy_pb2 as pb

from .server_helpers import actions_of, start_request, step_request, stub_for


def memory_only_request(episode_id: str, step: int, seed: int) -> pb.StepRequest:
    req = step_request(episode_id, step, seed)
    req.memory_only = True
    return req


def state_tensors(state) -> dict[str, torch.Tensor]:
    """Every tensor of a PolicyState: the world slot table, the ego bank, and the per-episode constants."""
    out = {}
    for part in ("world", "ego"):
        mem = getattr(state.memory, part)
        for f in fields(mem):
            out[f"memory.{part}.{f.name}"] = getattr(mem, f.name)
    for f in fields(state):
        if f.name != "memory":
            out[f.name] = getattr(state, f.name)
    return out


def assert_same_state(a, b) -> None:
    ta, tb = state_tensors(a), state_tensors(b)
    assert ta.keys() == tb.keys()
    for name in ta:
        assert torch.equal(ta[name], tb[name]), name


def world_without_id(ws: pb.WorldState) -> pb.WorldState:
    out = pb.WorldState()
    out.CopyFrom(ws)
    out.ClearField("episode_id")
    return out


def test_memory_only_step_updates_memory_like_a_full_step(make_server, policy):
    srv = make_server(max_batch=1, metrics_port=0)
    stub, ch = stub_for(srv.target)
    full = stub.StartEpisode(start_request(90)).episode_id
    mem = stub.StartEpisode(start_request(90)).episode_id
    episodes = srv.server.store._episodes
    for i in range(3):
        rf = stub.Step(step_request(full, i, 90))
        rm = stub.Step(memory_only_request(mem, i, 90))
        assert len(rf.actions) == policy.config.chunk_len
        assert rm.step_index == i and not rm.replayed and len(rm.actions) == 0
        assert rm.memory == rf.memory and rm.memory.world_tokens > 0
        assert rm.timing.total_ms > 0 and rm.timing.batch_size == 1
        assert_same_state(episodes[mem].state, episodes[full].state)
        wf = stub.GetWorldState(pb.GetWorldStateRequest(episode_id=full))
        wm = stub.GetWorldState(pb.GetWorldStateRequest(episode_id=mem))
        assert world_without_id(wm) == world_without_id(wf) and wm.step_index == i
    # the memories agree, so the next full step samples the same chunk in both episodes
    np.testing.assert_array_equal(
        actions_of(stub.Step(step_request(mem, 3, 90))), actions_of(stub.Step(step_request(full, 3, 90)))
    )
    assert srv.server.metrics.steps._value.get() == 8  # memory-only steps are counted as steps
    assert srv.server.metrics.step_latency._sum.get() > 0
    summary = stub.EndEpisode(pb.EndEpisodeRequest(episode_id=mem))
    assert summary.steps == 4 and summary.latency.max_ms > 0
    ch.close()


def test_memory_only_step_is_replayed_on_retry(server):
    stub, ch = stub_for(server.target)
    eid = stub.StartEpisode(start_request(91)).episode_id
    first = stub.Step(memory_only_request(eid, 0, 91))
    replays = server.server.metrics.replays._value.get()
    again = stub.Step(memory_only_request(eid, 0, 91))
    assert again.replayed and again.step_index == 0 and len(again.actions) == 0
    assert again.memory == first.memory
    assert server.server.metrics.replays._value.get() == replays + 1
    # a retry replays the stored answer whatever it asks for: no actions appear for a memory-only step
    retried_full = stub.Step(step_request(eid, 0, 91))
    assert retried_full.replayed and len(retried_full.actions) == 0
    assert server.server.store._episodes[eid].next_step == 1
    ch.close()


def test_memory_only_steps_over_the_stream(server, policy):
    stub, ch = stub_for(server.target)
    eid = stub.StartEpisode(start_request(92)).episode_id
    reqs = [memory_only_request(eid, i, 92) if i % 2 else step_request(eid, i, 92) for i in range(4)]
    rs = list(stub.StreamSteps(iter(reqs)))
    assert [r.step_index for r in rs] == [0, 1, 2, 3]
    assert [len(r.actions) for r in rs] == [policy.config.chunk_len, 0, policy.config.chunk_len, 0]
    ch.close()


def test_mixed_batch_gives_the_full_step_its_own_actions(make_server, policy):
    """A memory-only step and a full step of two episodes queued together: they share one policy.step, the
    memory-only one gets no actions and the full one the same actions as the same episode stepped alone."""
    srv = make_server(max_batch=8, max_batch_wait_ms=10.0)
    stub, ch = stub_for(srv.target)
    alone = stub.StartEpisode(start_request(93)).episode_id
    expected = actions_of(stub.Step(step_request(alone, 0, 93)))
    gate_eid = stub.StartEpisode(start_request(94)).episode_id
    full = stub.StartEpisode(start_request(93)).episode_id
    mem = stub.StartEpisode(start_request(95)).episode_id

    entered, release = threading.Event(), threading.Event()
    calls: list[tuple[int, bool]] = []  # (episodes, sample) of each policy.step after the gate
    real_step = policy.observe

    def recording_step(state, obs, sample=True):
        if not entered.is_set():  # hold the worker in the first step while the other two queue up
            entered.set()
            release.wait(30)
        else:
            calls.append((len(obs), sample))
        return real_step(state, obs, sample=sample)

    out: dict = {}

    def call(name, fn):
        out[name] = fn()

    policy.observe = recording_step
    threads: list[threading.Thread] = []
    try:
        tg = threading.Thread(target=call, args=("gate", lambda: stub.Step(step_request(gate_eid, 0, 94), timeout=60)))
        tg.start()
        threads.append(tg)
        assert entered.wait(30)
        tf = threading.Thread(target=call, args=("full", lambda: stub.Step(step_request(full, 0, 93), timeout=60)))
        tm = threading.Thread(target=call, args=("mem", lambda: stub.Step(memory_only_request(mem, 0, 95), timeout=60)))
        threads += [tf, tm]
        tf.start()
        tm.start()
        deadline = time.time() + 30
        while srv.server.batcher.queued() < 2 and time.time() < deadline:
            time.sleep(0.01)
        assert srv.server.batcher.queued() == 2
    finally:
        release.set()
        for t in threads:
            t.join(60)
        del policy.observe  # restore the bound method
    assert len(calls) == 1 and calls[0][0] == 2 and sorted(calls[0][1]) == [False, True]  # one policy.step
    assert len(out["mem"].actions) == 0 and out["mem"].memory.world_tokens > 0
    assert out["full"].timing.batch_size == 2
    # batched with another episode: the same chunk up to float rounding of the larger matmuls
    np.testing.assert_allclose(actions_of(out["full"]), expected, atol=1e-6, rtol=0)
    ch.close()
