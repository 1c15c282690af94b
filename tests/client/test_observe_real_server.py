"""``observe`` (a memory-only step) through the real service: no actions come back, the episode's
memory still advances, and the next full step answers as if every earlier step had been a full one."""

from __future__ import annotations

import numpy as np
import pytest

from atlasvla_client.client import PolicyClient
from atlasvla_client.requests import StepInput

H, W = 48, 64
INTRINSICS = dict(fx=60.0, fy=60.0, cx=W / 2, cy=H / 2, width=W, height=H)


def _inp(step: int) -> StepInput:
    rng = np.random.default_rng(1000 + step)
    rgb = np.kron(rng.integers(0, 256, (H // 8, W // 8, 3), dtype=np.uint8), np.ones((8, 8, 1), np.uint8))
    T = np.diag([1.0, -1.0, -1.0, 1.0])  # camera looking down
    T[:3, 3] = [0.4 + 0.01 * step, 0.0, 0.3]
    depth = (0.3 + 0.4 * rng.random((H, W))).astype(np.float32)
    return StepInput(step, rgb, ee_pose=T, gripper=0.0, depth=depth, timestamp=1.7e9 + step)


@pytest.fixture(scope="module")
def server():
    pytest.importorskip("torch")
    from atlasvla.model.policy import AtlasPolicy
    from atlasvla.server.background import BackgroundServer
    from atlasvla.server.settings import ServerSettings

    settings = ServerSettings(
        host="127.0.0.1", port=0, metrics_port=-1, threads=2, max_batch=4, max_batch_wait_ms=5.0, drain_grace_s=2.0
    )
    srv = BackgroundServer(settings, policy=AtlasPolicy.from_preset("tiny", seed=0)).start()
    try:
        yield srv
    finally:
        srv.stop()


def _episode(client: PolicyClient, observe_steps: set, steps: int = 4) -> list:
    ep = client.start_episode("put the red cube in the bowl", INTRINSICS, np.eye(4), seed=3)
    with ep.stream() as s:
        out = [s.observe(_inp(t)) if t in observe_steps else s.step(_inp(t)) for t in range(steps)]
    summary = ep.end()
    assert summary.steps == steps
    return out


def test_observe_returns_no_actions_and_the_next_step_still_works(server) -> None:
    with PolicyClient(server.target, timeout_s=60.0) as client:
        full = _episode(client, observe_steps=set())
        mixed = _episode(client, observe_steps={1, 2})
    for t in (1, 2):
        r = mixed[t]
        assert r.step_index == t and r.actions.shape[0] == 0 and r.action_steps.shape == (0,)
        assert r.memory["world_tokens"] == full[t].memory["world_tokens"]  # the memory saw the frame
    for t in (0, 3):
        assert mixed[t].actions.shape == (16, 7) and mixed[t].action_steps.tolist() == list(range(t, t + 16))
    # the same memory and the per-step noise: the chunk after memory-only steps is the full run's chunk
    np.testing.assert_allclose(mixed[3].actions, full[3].actions, rtol=0, atol=1e-5)


def test_unary_observe(server) -> None:
    with PolicyClient(server.target, timeout_s=60.0) as client:
        ep = client.start_episode("put the red cube in the bowl", INTRINSICS, np.eye(4), seed=4)
        assert ep.step(_inp(0)).actions.shape == (16, 7)
        assert ep.observe(_inp(1)).actions.shape[0] == 0
        assert ep.step(_inp(2)).actions.shape == (16, 7)
        assert ep.end().steps == 3
