"""A step that takes seconds (the paper preset's takes tens of seconds to minutes on a CPU) does not break the
service: health and the other calls answer during it, a drain waits for it, clients say which deadline ran out.

The slow model is real: the tiny network sampling each chunk with 800 DDIM steps instead of its 10, so one step
is about 1.3 s of real torch compute on the inference worker thread (one torch thread, 2-core CPU), with the GIL
taken between its small ops as a big model's eager step does. Nothing sleeps and nothing is mocked.
"""

from __future__ import annotations

import asyncio
import threading
import time

import grpc
import numpy as np
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc

from atlasvla.server.background import BackgroundServer
from atlasvla.server.lifecycle import DRAIN_STEP_FACTOR, drain_wait_s
from atlasvla_client._proto import policy_pb2 as pb

from .server_helpers import (
    gated_policy_step,
    make_settings,
    noticed_policy_step,
    rpc_error,
    start_request,
    step_request,
    stub_for,
)

SERVING = health_pb2.HealthCheckResponse.SERVING
SLOW_DDIM_STEPS = 800


def slow_settings(**overrides):
    """A test server for the slow model: one torch thread (two make its many small ops slower), no warm-up."""
    return make_settings(warm_up=False, threads=1, **overrides)


@pytest.fixture(scope="module")
def slow_policy():
    from atlasvla.model.policy import AtlasPolicy

    return AtlasPolicy.from_preset("tiny", seed=0, ddim_steps=SLOW_DDIM_STEPS, train_timesteps=SLOW_DDIM_STEPS)


def _in_thread(fn, *args, **kw) -> tuple[threading.Thread, dict]:
    """``fn(*args, **kw)`` in a thread; the dict gets "value" or "error" and "s" (its wall time)."""
    out: dict = {}

    def run() -> None:
        t0 = time.perf_counter()
        try:
            out["value"] = fn(*args, **kw)
        except grpc.RpcError as exc:
            out["error"] = exc
        out["s"] = time.perf_counter() - t0

    t = threading.Thread(target=run)
    t.start()
    return t, out


def test_health_stays_serving_and_other_calls_answer_at_once_while_a_step_takes_seconds(slow_policy):
    """The real tiny network with 800 DDIM steps (module docstring) steps for over a second on the worker thread;
    meanwhile health is polled every 50 ms, and GetServerInfo and another robot's StartEpisode are called."""
    with BackgroundServer(slow_settings(), policy=slow_policy) as srv:
        stub, ch = stub_for(srv.target)
        health = health_pb2_grpc.HealthStub(ch)
        eid = stub.StartEpisode(start_request(1)).episode_id
        polls: list[tuple[float, int]] = []
        answered: dict[str, float] = {}
        during: dict[str, bool] = {}  # the call came back while the step was still running (not queued behind it)
        with noticed_policy_step(slow_policy) as entered:
            step, result = _in_thread(stub.Step, step_request(eid, 0, 1), timeout=120)
            assert entered.wait(30)
            while step.is_alive():
                t0 = time.perf_counter()
                status = health.Check(health_pb2.HealthCheckRequest(service=""), timeout=5).status
                polls.append((time.perf_counter() - t0, status))
                if "info" not in answered:
                    t0 = time.perf_counter()
                    stub.GetServerInfo(pb.GetServerInfoRequest(), timeout=5)
                    answered["info"] = time.perf_counter() - t0
                    during["info"] = step.is_alive()
                elif "start" not in answered:  # a second robot starts its episode while the first one steps
                    t0 = time.perf_counter()
                    stub.StartEpisode(start_request(2), timeout=5)
                    answered["start"] = time.perf_counter() - t0
                    during["start"] = step.is_alive()
                time.sleep(0.05)
            step.join()
        ch.close()
    assert result["value"].step_index == 0 and len(result["value"].actions) == 16
    assert result["s"] > 0.8, result["s"]  # the step did last about a second or more: the checks ran during it
    assert during == {"info": True, "start": True}, (during, answered, result["s"])
    assert max(answered.values()) < result["s"] / 2, answered  # far less than a step: not behind it
    assert {status for _, status in polls} == {SERVING}
    assert len(polls) >= 5 and max(s for s, _ in polls) < result["s"] / 2, polls  # health never waited for the step


def test_a_drain_started_mid_step_answers_that_step_and_its_snapshot_holds_it(slow_policy, tmp_path):
    """The slow real model (module docstring) against a drain grace of 0.1 s: the drain waits for the step."""
    from atlasvla.server.snapshots import read_snapshot

    grace = 0.1  # far shorter than a step
    settings = slow_settings(state_dir=str(tmp_path), drain_grace_s=grace)
    srv = BackgroundServer(settings, policy=slow_policy).start()
    try:
        stub, ch = stub_for(srv.target)
        eid = stub.StartEpisode(start_request(3)).episode_id
        stub.Step(step_request(eid, 0, 3), timeout=120)  # the server has now seen how long a step takes
        checkpoint_id = stub.GetServerInfo(pb.GetServerInfoRequest()).checkpoint_id
        longest = srv.server.batcher.longest_batch_s
        assert longest > 0.5
        with noticed_policy_step(slow_policy) as entered:
            step, result = _in_thread(stub.Step, step_request(eid, 1, 3), timeout=120)
            assert entered.wait(30)
            t0 = time.perf_counter()
            srv.run_coro(srv.server.drain(), 120)  # with the settings' grace
            drained_s = time.perf_counter() - t0
            step.join(60)
        ch.close()
    finally:
        srv.stop()
    assert "error" not in result, result["error"]
    assert result["value"].step_index == 1 and len(result["value"].actions) == 16  # the response reached the client
    assert grace < drained_s < drain_wait_s(grace, longest) + 5.0
    (manifest,) = tmp_path.glob("ep_*.json")
    snap = read_snapshot(manifest, checkpoint_id)
    assert snap.episode_id == eid and snap.next_step == 2  # the snapshot holds the step that was in flight
    assert snap.last_response is not None and snap.last_response.step_index == 1


def test_a_drain_waits_for_a_stuck_step_no_longer_than_three_times_the_longest_step(make_server, policy):
    """The stretched wait is bounded: a step held in the model far longer than any step seen (the real tiny
    model, held by a gate) is cut off at max(grace, 3 x the longest step), and the drain goes on."""
    srv = make_server(warm_up=False, drain_grace_s=0.2)
    stub, ch = stub_for(srv.target)
    eid = stub.StartEpisode(start_request(4)).episode_id
    stub.Step(step_request(eid, 0, 4))
    bound = drain_wait_s(0.2, srv.server.batcher.longest_batch_s)
    assert bound < 1.0  # tiny steps take tens of ms
    with gated_policy_step(policy) as entered:
        step, result = _in_thread(stub.Step, step_request(eid, 1, 4), timeout=60)
        assert entered.wait(30)
        fut = asyncio.run_coroutine_threadsafe(srv.server.drain(), srv.loop)
        step.join(10)  # the call is cut off while the model still holds the step
        assert not step.is_alive() and "error" in result
    fut.result(60)
    ch.close()
    assert result["error"].code() == grpc.StatusCode.UNAVAILABLE  # a client retries that elsewhere
    assert result["s"] < bound + 3.0, (result["s"], bound)


def test_the_drain_wait_is_the_grace_or_three_times_the_longest_step():
    assert DRAIN_STEP_FACTOR == 3.0
    assert drain_wait_s(30.0, 0.02) == 30.0  # the tiny model: the grace as set
    assert drain_wait_s(30.0, 40.0) == 120.0  # a paper-preset step on a CPU: the grace stretches


def test_a_client_deadline_shorter_than_a_step_names_timeout_s_and_how_to_raise_it(slow_policy, capsys):
    from atlasvla_client import PolicyClient
    from atlasvla_client.cli import main as client_cli
    from atlasvla_client.errors import PolicyError

    from .server_helpers import H, W, ee_pose, frame

    with BackgroundServer(slow_settings(), policy=slow_policy) as srv:
        with PolicyClient(srv.target, timeout_s=0.4, retries=0) as client:
            intrinsics = dict(fx=60.0, fy=60.0, cx=W / 2, cy=H / 2, width=W, height=H)
            ep = client.start_episode("put the red cube in the bowl", intrinsics, np.eye(4))
            with pytest.raises(PolicyError) as unary:
                client.step(ep.episode_id, 0, frame(5, 0), ee_pose=ee_pose(0), gripper=0.0)
            # the timed-out step ran to the end and was committed: its retry waits for it and gets its answer
            with PolicyClient(srv.target, timeout_s=120, retries=0) as patient:
                again = patient.step(ep.episode_id, 0, frame(5, 0), ee_pose=ee_pose(0), gripper=0.0)
            assert again.replayed and again.step_index == 0 and len(again.actions) == 16
            with client.stream(ep.episode_id) as stream, pytest.raises(PolicyError) as streamed:
                stream.step(1, frame(5, 1), ee_pose=ee_pose(1), gripper=0.0)
        assert client_cli(["smoke", "--target", srv.target, "--timeout", "0.4", "--steps", "1", "--retries", "0"]) == 1
    for err in (unary.value, streamed.value):
        assert err.code == grpc.StatusCode.DEADLINE_EXCEEDED
        assert "timeout_s=0.4 s" in str(err) and "PolicyClient(..., timeout_s=...)" in str(err), str(err)
    said = capsys.readouterr().err
    assert "DEADLINE_EXCEEDED" in said and "timeout_s=0.4 s" in said and "atlasvla-client --timeout" in said, said


def test_a_refused_call_during_a_long_step_is_still_answered_at_once(slow_policy):
    """Requests that fail validation never wait for the model: a bad step of another episode is refused while
    a step runs."""
    with BackgroundServer(slow_settings(), policy=slow_policy) as srv:
        stub, ch = stub_for(srv.target)
        first = stub.StartEpisode(start_request(6)).episode_id
        second = stub.StartEpisode(start_request(7)).episode_id
        with noticed_policy_step(slow_policy) as entered:
            step, result = _in_thread(stub.Step, step_request(first, 0, 6), timeout=120)
            assert entered.wait(30)
            bad = step_request(second, 0, 7)
            bad.ClearField("wrist_rgb")
            t0 = time.perf_counter()
            err = rpc_error(stub.Step, bad, timeout=5)
            refused_s = time.perf_counter() - t0
            still_stepping = step.is_alive()
            step.join(60)
        ch.close()
    assert err.code() == grpc.StatusCode.INVALID_ARGUMENT and "wrist_rgb" in err.details()
    assert still_stepping and refused_s < 0.5, refused_s
    assert result["value"].step_index == 0
