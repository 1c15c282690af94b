"""run_episode: the closed loop through an in-process EpisodeClient and through the real gRPC service."""

from __future__ import annotations

import json
import os
from dataclasses import dataclass

import numpy as np
import pytest

from atlasvla_client.envs.pybullet.bridge import EpisodeResult, run_episode
from atlasvla_client.envs.pybullet.expert import ScriptedExpert
from atlasvla_client.executor import ActionChunkExecutor
from atlasvla_client.requests import StepInput


@dataclass
class _Result:
    actions: np.ndarray
    action_steps: np.ndarray
    timing: dict


class ExpertPolicyClient:
    """In-process EpisodeClient: answers each step with a 16-action chunk whose first action is the
    scripted expert's (it peeks at the env's privileged state, which only a test may); a memory-only
    step (observe) advances the expert the same way and answers without actions."""

    def __init__(self, env):
        self.env = env
        self.calls = []
        self.ended = []
        self.observed = []

    def start_episode(self, instruction, intrinsics, hand_to_camera, robot_id="", seed=0):
        self.calls.append(("start", instruction, dict(intrinsics), np.array(hand_to_camera), seed))
        self.expert = None
        self.next_step = 0
        return type("Ep", (), {"episode_id": f"ep-{len(self.calls)}"})()

    def _expert_action(self, inp: StepInput) -> np.ndarray:
        assert inp.step_index == self.next_step, "steps must be consecutive"
        self.next_step += 1
        assert inp.rgb.shape == (self.env.intrinsics.height, self.env.intrinsics.width, 3)
        assert inp.depth is not None and inp.depth.shape == inp.rgb.shape[:2]
        obs = dict(ee_pose=inp.ee_pose, gripper=inp.gripper, state=self.env.privileged_state())
        if self.expert is None:
            self.expert = ScriptedExpert(seed=0)
            self.expert.reset(obs)
        return self.expert.act(obs)

    def stream(self, episode_id):
        client = self

        class Session:
            closed = False

            def step(self, inp: StepInput, /) -> _Result:
                a = client._expert_action(inp)
                chunk = np.zeros((16, 7), np.float32)
                chunk[:, 6] = a[6]
                chunk[0] = a
                return _Result(chunk, inp.step_index + np.arange(16), {"total_ms": 1.0})

            def observe(self, inp: StepInput, /) -> _Result:
                client._expert_action(inp)
                client.observed.append(inp.step_index)
                return _Result(np.zeros((0, 7), np.float32), np.zeros(0, np.int64), {"total_ms": 1.0})

            def close(self) -> None:
                self.closed = True

        return Session()

    def end_episode(self, episode_id, success=None):
        self.ended.append((episode_id, success))
        return {"episode_id": episode_id, "success": success}


def test_bridge_closed_loop_with_in_process_policy(make_env, tmp_path):
    env = make_env("pick-place", image_size=128)
    client = ExpertPolicyClient(env)
    video = str(tmp_path / "ep.gif")
    res = run_episode(
        client, env, "pick-place", seed=4, executor=ActionChunkExecutor("open_loop", 1), record=True, video_path=video
    )
    assert isinstance(res, EpisodeResult)
    assert res.success and 20 < res.steps < 150
    assert len(res.latencies) == res.steps and res.server_latencies == [1.0] * res.steps
    assert res.inference_steps == list(range(res.steps)) and client.observed == []
    assert len(res.frames) == res.steps + 1 and res.frames[0].shape == (240, 240 + 320, 3)
    assert res.video_path == video and os.path.getsize(video) > 1000
    start = client.calls[0]
    assert start[1] == env.instruction == res.instruction
    assert start[2] == env.intrinsics.as_dict()
    np.testing.assert_array_equal(start[3], env.hand_to_camera)
    assert client.ended == [(res.episode_id, True)]
    assert res.latency_percentiles()["p50_ms"] >= 0
    # the task's bookkeeping at the end, in plain JSON types
    assert res.task_state["name"] == "pick-place" and res.task_state["instruction"] == res.instruction
    assert json.loads(json.dumps(res.task_state)) == res.task_state


def test_bridge_open_loop_chunks_fail_and_report(make_env):
    """With 16-step open loop the chunk (one expert action + 15 no-ops) cannot finish in 20 steps:
    the episode ends at the step limit and EndEpisode reports failure."""
    env = make_env("pick-place", image_size=128)
    client = ExpertPolicyClient(env)
    res = run_episode(client, env, "pick-place", seed=4, executor=ActionChunkExecutor("open_loop", 16), max_steps=20)
    assert not res.success and res.steps == 20
    assert res.inference_steps == [0, 16]
    assert client.observed == [t for t in range(20) if t not in (0, 16)]  # every other frame still goes out
    assert client.ended == [(res.episode_id, False)]
    with pytest.raises(ValueError, match="render"):
        run_episode(client, make_env("pick-place", render_wrist=False), "pick-place", seed=0)


@pytest.mark.slow
def test_bridge_against_the_real_service(make_env):
    """A few steps through the real gRPC service (tiny untrained policy) with the real PolicyClient."""
    pytest.importorskip("torch")
    from atlasvla.model.policy import AtlasPolicy
    from atlasvla.server.background import BackgroundServer
    from atlasvla.server.settings import ServerSettings
    from atlasvla_client.client import PolicyClient

    settings = ServerSettings(
        host="127.0.0.1", port=0, metrics_port=-1, threads=2, max_batch=4, max_batch_wait_ms=5.0, drain_grace_s=2.0
    )
    srv = BackgroundServer(settings, policy=AtlasPolicy.from_preset("tiny", seed=0)).start()
    try:
        env = make_env("pick-place-order", image_size=128)
        with PolicyClient(srv.target, timeout_s=60.0) as client:  # a generous deadline on a loaded machine
            res = run_episode(
                client, env, "pick-place-order", seed=1, executor=ActionChunkExecutor("open_loop", 2), max_steps=4
            )
        assert res.steps == 4 and not res.success
        assert res.inference_steps == [0, 2] and len(res.latencies) == 4
        assert len(res.server_latencies) == 4
        assert res.summary.steps == 4 and res.summary.success is False
        assert res.task_state["entered"] == [] and len(res.task_state["order"]) == 2 and not res.failed_early
    finally:
        srv.stop()
