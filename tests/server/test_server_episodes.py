"""Episodes over a real loopback server with the real tiny policy: unary, stream, batching, retries, expiry."""

from __future__ import annotations

import threading
import time

import grpc
import numpy as np
import pytest

from atlasvla_client._proto import policy_pb2 as pb

from .server_helpers import (
    actions_of,
    gated_policy_step,
    rpc_error,
    run_stream,
    run_unary,
    start_request,
    step_request,
    stub_for,
)


def check_response(resp: pb.StepResponse, eid: str, step: int, policy) -> None:
    cfg = policy.config
    assert resp.episode_id == eid
    assert resp.step_index == step
    assert not resp.replayed
    assert len(resp.actions) == cfg.chunk_len
    assert [a.step_index for a in resp.actions] == list(range(step, step + cfg.chunk_len))
    acts = actions_of(resp)
    assert acts.shape == (cfg.chunk_len, cfg.action_dim)
    assert np.isfinite(acts).all()
    assert set(np.unique(acts[:, 6]).tolist()) <= {0.0, 1.0}  # gripper exactly binary on the wire
    t = resp.timing
    assert t.total_ms > 0 and t.model_ms > 0 and t.batch_size >= 1
    assert t.total_ms >= t.model_ms
    m = resp.memory
    assert m.world_capacity == cfg.world_capacity and m.ego_capacity == cfg.ego_len
    assert 0 < m.world_tokens <= m.world_capacity
    assert 0 < m.ego_entries <= m.ego_capacity


def test_server_info(server, policy):
    stub, ch = stub_for(server.target)
    info = stub.GetServerInfo(pb.GetServerInfoRequest())
    cfg = policy.config
    assert info.preset == "tiny"
    assert info.checkpoint_id == policy.checkpoint_id
    assert info.chunk_length == cfg.chunk_len == 16
    assert cfg.execute_steps == 0 and info.execute_steps == 16  # 0 in the config: the whole chunk
    assert (info.cfg_scale, info.noise_scale, info.ddim_steps) == (cfg.cfg_scale, cfg.noise_scale, cfg.ddim_steps)
    assert info.image_height == info.image_width == cfg.image_size
    assert list(info.action_space.dimension_names) == ["dx", "dy", "dz", "drx", "dry", "drz", "gripper"]
    assert info.action_space.mode == pb.ACTION_MODE_DELTA_EE
    assert len(info.action_space.low) == len(info.action_space.high) == 7
    assert "0=open" in info.action_space.gripper_convention
    assert set(info.image_encodings) == {"jpeg", "png", "raw"}
    assert info.world_capacity == cfg.world_capacity and info.ego_capacity == cfg.ego_len
    assert info.voxel_size == pytest.approx(cfg.voxel_size)
    assert info.ddim_steps == cfg.ddim_steps and info.cfg_scale == pytest.approx(cfg.cfg_scale)
    assert info.max_message_bytes == server.settings.max_message_bytes
    ch.close()


def test_full_episode_unary(server, policy):
    stub, ch = stub_for(server.target)
    eid, responses = run_unary(stub, seed=1, steps=4)
    assert eid.startswith("ep_") and len(eid) > 20
    for i, r in enumerate(responses):
        check_response(r, eid, i, policy)
    assert responses[0].memory.world_anchored > 0
    world = stub.GetWorldState(pb.GetWorldStateRequest(episode_id=eid))
    assert world.step_index == 3
    summary = stub.EndEpisode(pb.EndEpisodeRequest(episode_id=eid, success=True))
    assert summary.steps == 4 and summary.success is True
    assert summary.duration_s > 0
    assert 0 < summary.latency.p50_ms <= summary.latency.p99_ms <= summary.latency.max_ms
    err = rpc_error(stub.Step, step_request(eid, 4, 1))
    assert err.code() == grpc.StatusCode.NOT_FOUND and "ended" in err.details()
    ch.close()


def test_full_episode_stream_matches_unary(server, policy):
    stub, ch = stub_for(server.target)
    eid_s, stream = run_stream(stub, seed=2, steps=5)
    assert [r.step_index for r in stream] == list(range(5))  # one response per request, in order
    for i, r in enumerate(stream):
        check_response(r, eid_s, i, policy)
    _, unary = run_unary(stub, seed=2, steps=5)
    for a, b in zip(stream, unary):
        np.testing.assert_allclose(actions_of(a), actions_of(b), atol=1e-4)
        assert a.memory.world_tokens == b.memory.world_tokens
    ch.close()


def test_stream_continues_an_episode_started_unary(server):
    stub, ch = stub_for(server.target)
    eid, first = run_unary(stub, seed=3, steps=2)
    more = list(stub.StreamSteps(iter([step_request(eid, i, 3) for i in range(2, 4)])))
    assert [r.step_index for r in more] == [2, 3]
    assert stub.Step(step_request(eid, 4, 3)).step_index == 4
    ch.close()


def test_eight_concurrent_episodes_equal_sequential(make_server, policy):
    """On one server with batching on: 8 episodes run one after another, then the same 8 concurrently
    (one stream each, batched together) give the same actions."""
    n_eps, n_steps = 8, 3
    srv = make_server(max_batch=8, max_batch_wait_ms=50.0)
    stub, ch = stub_for(srv.target)
    instructions = [f"task {k}: stack block {k} on the plate" for k in range(n_eps)]
    sequential = []
    for k in range(n_eps):
        eid, rs = run_unary(stub, seed=100 + k, steps=n_steps, instruction=instructions[k])
        stub.EndEpisode(pb.EndEpisodeRequest(episode_id=eid))
        assert all(r.timing.batch_size == 1 for r in rs)
        sequential.append([actions_of(r) for r in rs])

    results: dict[int, list] = {}
    errors: list[BaseException] = []
    barrier = threading.Barrier(n_eps)

    def robot(k: int) -> None:
        try:
            eid = stub.StartEpisode(start_request(100 + k, instructions[k])).episode_id
            barrier.wait(30)

            def reqs():
                for i in range(n_steps):
                    yield step_request(eid, i, 100 + k)

            results[k] = list(stub.StreamSteps(reqs()))
        except BaseException as exc:  # surfaced below
            errors.append(exc)

    threads = [threading.Thread(target=robot, args=(k,)) for k in range(n_eps)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(120)
    assert not errors, errors
    batch_sizes = [r.timing.batch_size for rs in results.values() for r in rs]
    assert max(batch_sizes) > 1, f"no step was batched: {batch_sizes}"
    for k in range(n_eps):
        assert [r.step_index for r in results[k]] == list(range(n_steps))
        for i in range(n_steps):
            np.testing.assert_allclose(actions_of(results[k][i]), sequential[k][i], atol=1e-4, rtol=1e-4)
    ch.close()


def test_retry_replays_without_stepping_twice(server):
    stub, ch = stub_for(server.target)
    # reference: 3 plain steps
    _, ref = run_unary(stub, seed=5, steps=3)
    eid = stub.StartEpisode(start_request(5)).episode_id
    r0 = stub.Step(step_request(eid, 0, 5))
    again = stub.Step(step_request(eid, 0, 5))
    assert again.replayed and again.step_index == 0
    np.testing.assert_array_equal(actions_of(again), actions_of(r0))
    assert again.memory == r0.memory
    # a retry does not re-validate or re-step: even a different payload replays the stored answer
    assert stub.Step(pb.StepRequest(episode_id=eid, step_index=0)).replayed
    r1 = stub.Step(step_request(eid, 1, 5))
    assert not r1.replayed
    assert stub.Step(step_request(eid, 1, 5)).replayed
    r2 = stub.Step(step_request(eid, 2, 5))
    # memory was stepped exactly once per index: same as the reference episode
    for a, b in zip((r0, r1, r2), ref):
        np.testing.assert_allclose(actions_of(a), actions_of(b), atol=1e-4)
        assert a.memory.world_tokens == b.memory.world_tokens and a.memory.ego_entries == b.memory.ego_entries
    summary = stub.EndEpisode(pb.EndEpisodeRequest(episode_id=eid))
    assert summary.steps == 3
    ch.close()


def test_out_of_order_step_index(server):
    stub, ch = stub_for(server.target)
    eid = stub.StartEpisode(start_request(6)).episode_id
    err = rpc_error(stub.Step, step_request(eid, 1, 6))
    assert err.code() == grpc.StatusCode.FAILED_PRECONDITION and "must be 0" in err.details()
    for i in range(3):
        stub.Step(step_request(eid, i, 6))
    for bad in (0, 1, 4, 10, -1):  # backwards (not the last) or skipping
        err = rpc_error(stub.Step, step_request(eid, bad, 6))
        assert err.code() == grpc.StatusCode.FAILED_PRECONDITION, bad
        assert "expected 3" in err.details()
    # over the stream too: the error ends the stream after the good responses
    call = stub.StreamSteps(iter([step_request(eid, 3, 6), step_request(eid, 5, 6)]))
    got = []
    with pytest.raises(grpc.RpcError) as ei:
        for r in call:
            got.append(r.step_index)
    assert got == [3] and ei.value.code() == grpc.StatusCode.FAILED_PRECONDITION
    assert stub.Step(step_request(eid, 4, 6)).step_index == 4  # still usable
    ch.close()


def test_world_state_returns_the_map(server, policy):
    stub, ch = stub_for(server.target)
    eid, rs = run_unary(stub, seed=7, steps=3)
    ws = stub.GetWorldState(pb.GetWorldStateRequest(episode_id=eid))
    from atlasvla_client.tensors import tensor_to_numpy

    centers = tensor_to_numpy(ws.centers, field="centers")
    centroids = tensor_to_numpy(ws.centroids, field="centroids")
    weights = tensor_to_numpy(ws.weights, field="weights")
    last_seen = tensor_to_numpy(ws.last_seen, field="last_seen")
    anchored = tensor_to_numpy(ws.anchored, field="anchored")
    M = rs[-1].memory.world_tokens
    assert centers.shape == (M, 3) and centroids.shape == (M, 3)
    assert weights.shape == last_seen.shape == anchored.shape == (M,)
    assert centers.dtype == np.float32 and last_seen.dtype == np.int64 and anchored.dtype == np.uint8
    assert int(anchored.sum()) == rs[-1].memory.world_anchored
    assert ws.voxel_size == pytest.approx(policy.config.voxel_size) and ws.capacity == policy.config.world_capacity
    assert ws.step_index == 2 and last_seen.max() <= 2
    # the voxel centres lie within half a voxel of the fused points
    assert np.abs(centers - centroids).max() <= ws.voxel_size / 2 + 1e-4
    assert (weights > 0).all()
    ch.close()


def test_max_episodes_is_resource_exhausted_without_disturbing_others(make_server):
    srv = make_server(max_episodes=2)
    stub, ch = stub_for(srv.target)
    a = stub.StartEpisode(start_request(10)).episode_id
    b = stub.StartEpisode(start_request(11)).episode_id
    stub.Step(step_request(a, 0, 10))
    err = rpc_error(stub.StartEpisode, start_request(12))
    assert err.code() == grpc.StatusCode.RESOURCE_EXHAUSTED and "maximum of 2" in err.details()
    assert stub.Step(step_request(a, 1, 10)).step_index == 1
    assert stub.Step(step_request(b, 0, 11)).step_index == 0
    stub.EndEpisode(pb.EndEpisodeRequest(episode_id=a))
    c = stub.StartEpisode(start_request(12)).episode_id  # a slot is free again
    assert stub.Step(step_request(c, 0, 12)).step_index == 0
    assert stub.Step(step_request(b, 1, 11)).step_index == 1
    ch.close()


def test_idle_expiry(make_server):
    srv = make_server(episode_idle_timeout_s=1.2, metrics_port=0)
    stub, ch = stub_for(srv.target)
    start = stub.StartEpisode(start_request(20))
    assert start.idle_timeout_s == pytest.approx(1.2)
    eid = start.episode_id
    keep = stub.StartEpisode(start_request(21)).episode_id
    stub.Step(step_request(eid, 0, 20))
    t_last = time.monotonic()
    for i in range(6):  # `keep` stays alive by calling more often than the timeout (slack for a loaded machine)
        time.sleep(0.25)
        stub.Step(step_request(keep, i, 21))
    while time.monotonic() - t_last < 1.6:
        time.sleep(0.05)
    err = rpc_error(stub.Step, step_request(eid, 1, 20))
    assert err.code() == grpc.StatusCode.NOT_FOUND
    assert "expired after idle timeout" in err.details() and eid in err.details()
    err = rpc_error(stub.GetWorldState, pb.GetWorldStateRequest(episode_id=eid))
    assert err.code() == grpc.StatusCode.NOT_FOUND and "expired" in err.details()
    assert stub.Step(step_request(keep, 6, 21)).step_index == 6
    err = rpc_error(stub.Step, step_request("ep_never_existed", 0, 0))
    assert err.code() == grpc.StatusCode.NOT_FOUND and "not found" in err.details()
    assert srv.server.metrics.episodes_expired._value.get() == 1
    ch.close()


def test_client_disconnect_mid_stream_leaves_episode_usable(server):
    stub, ch = stub_for(server.target)
    eid = stub.StartEpisode(start_request(30)).episode_id
    gate = threading.Event()

    def reqs():
        yield step_request(eid, 0, 30)
        gate.wait(10)  # keep the stream open while the step is in flight

    call = stub.StreamSteps(reqs())
    time.sleep(0.01)
    call.cancel()  # the robot goes away before (or while) its step is answered
    gate.set()
    with pytest.raises(grpc.RpcError) as ei:
        list(call)
    assert ei.value.code() == grpc.StatusCode.CANCELLED
    time.sleep(0.3)
    # the episode is intact: step 0 is either replayed (it was committed) or stepped fresh
    r0 = stub.Step(step_request(eid, 0, 30))
    assert r0.step_index == 0
    r1 = stub.Step(step_request(eid, 1, 30))
    assert r1.step_index == 1 and not r1.replayed
    # a new stream picks up where it left off
    rs = list(stub.StreamSteps(iter([step_request(eid, 2, 30), step_request(eid, 3, 30)])))
    assert [r.step_index for r in rs] == [2, 3]
    ch.close()


def test_with_the_client_library(make_server, tmp_path):
    """The thin client (atlasvla_client.PolicyClient) against the real server, token auth on."""
    from atlasvla_client import PolicyClient

    from .server_helpers import H, W, depth_map, ee_pose, frame

    tokens = tmp_path / "tokens.txt"
    tokens.write_text("tok-1 arm-1\n")
    srv = make_server(auth_tokens_file=str(tokens))
    with PolicyClient(srv.target, token="tok-1") as client:
        assert client.server_info().chunk_length == 16
        h2c = np.eye(4)
        ep = client.start_episode(
            "open the drawer", dict(fx=60.0, fy=60.0, cx=W / 2, cy=H / 2, width=W, height=H), h2c, seed=9
        )
        first = ep.step(0, frame(9, 0), ee_pose=ee_pose(0), gripper=0.0, depth=depth_map(9, 0))
        assert first.actions.shape == (16, 7) and list(first.action_steps) == list(range(16))
        with ep.stream() as session:
            for i in range(1, 4):
                r = session.step(i, frame(9, i), ee_pose=ee_pose(i), gripper=0.0, depth=depth_map(9, i))
                assert r.step_index == i and not r.replayed
        world = ep.world_state()
        assert len(world["centers"]) == r.memory["world_tokens"]
        summary = ep.end(success=False)
        assert summary.steps == 4 and summary.success is False


def test_calls_waiting_on_an_ended_episode_do_not_step_it(server, policy):
    """EndEpisode waits for the in-flight step; a step queued behind EndEpisode gets NOT_FOUND."""
    stub, ch = stub_for(server.target)
    eid = stub.StartEpisode(start_request(31)).episode_id
    stub.Step(step_request(eid, 0, 31))
    out: dict = {}

    def call(name, fn):
        try:
            out[name] = fn()
        except grpc.RpcError as exc:
            out[name] = exc

    with gated_policy_step(policy) as entered:
        ta = threading.Thread(target=call, args=("a", lambda: stub.Step(step_request(eid, 1, 31), timeout=60)))
        ta.start()
        assert entered.wait(30)
        te = threading.Thread(target=call, args=("end", lambda: stub.EndEpisode(pb.EndEpisodeRequest(episode_id=eid))))
        te.start()
        time.sleep(0.3)
        tb = threading.Thread(target=call, args=("b", lambda: stub.Step(step_request(eid, 2, 31), timeout=60)))
        tb.start()
        time.sleep(0.3)
    for t in (ta, te, tb):
        t.join(60)
    assert out["a"].step_index == 1
    assert out["end"].steps == 2
    assert isinstance(out["b"], grpc.RpcError) and out["b"].code() == grpc.StatusCode.NOT_FOUND
    ch.close()
