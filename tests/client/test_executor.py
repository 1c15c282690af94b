"""ActionChunkExecutor: open-loop scheduling, temporal-ensembling blend, reset, gripper binarisation."""

from __future__ import annotations

import numpy as np
import pytest

from atlasvla_client.errors import ExecutorError
from atlasvla_client.executor import ActionChunkExecutor

L, D = 16, 7


def chunk(start: int, value: float = 0.0, gripper: float = 0.0, length: int = L):
    """A chunk whose action for step s has pose dims (value + s) and the given gripper."""
    steps = np.arange(start, start + length, dtype=np.int64)
    acts = np.zeros((length, D), np.float32)
    acts[:, :6] = (value + steps)[:, None]
    acts[:, 6] = gripper
    return steps, acts


def test_open_loop_schedule_and_actions() -> None:
    ex = ActionChunkExecutor("open_loop", open_loop_steps=4, chunk_length=L)
    assert ex.needs_inference(0)
    ex.add_chunk(*chunk(0, value=100.0))
    for t in range(4):
        assert not ex.needs_inference(t)
        a = ex.action_for(t)
        assert a.shape == (D,) and a[0] == 100.0 + t
    assert ex.needs_inference(4)
    with pytest.raises(ExecutorError, match="open loop"):
        ex.action_for(4)  # window used up, although the chunk covers it
    ex.add_chunk(*chunk(4, value=200.0))
    assert ex.num_chunks == 1  # open loop keeps only the newest
    assert ex.action_for(4)[0] == 204.0
    with pytest.raises(ExecutorError):
        ex.action_for(3)  # before the newest chunk


def test_open_loop_late_chunk_and_replay() -> None:
    ex = ActionChunkExecutor("open_loop", open_loop_steps=8)
    ex.add_chunk(*chunk(0, value=1.0))
    ex.add_chunk(*chunk(0, value=5.0))  # a replayed / re-requested step replaces the chunk
    assert ex.num_chunks == 1 and ex.action_for(0)[0] == 5.0
    ex.add_chunk(*chunk(3, value=9.0))  # inference may run early
    assert ex.action_for(3)[0] == 12.0
    assert not ex.needs_inference(10) and ex.needs_inference(11)


def test_reset_clears_state() -> None:
    for mode in ("open_loop", "blend"):
        ex = ActionChunkExecutor(mode, open_loop_steps=2)
        ex.add_chunk(*chunk(0, value=1.0))
        ex.add_chunk(*chunk(2, value=1.0))
        ex.reset()
        assert ex.num_chunks == 0 and ex.latest_start is None
        assert ex.needs_inference(0)
        with pytest.raises(ExecutorError, match="no chunk"):
            ex.action_for(0)
        ex.add_chunk(*chunk(0, value=7.0))  # a new episode restarts at step 0
        assert ex.action_for(0)[0] == 7.0
        ex.reset()
        ex.add_chunk(chunk(0)[0], np.zeros((L, 5)))  # action dims may change after reset


def test_time_going_backwards_without_reset_is_an_error() -> None:
    ex = ActionChunkExecutor("open_loop", open_loop_steps=4)
    ex.add_chunk(*chunk(8))
    with pytest.raises(ExecutorError, match="reset"):
        ex.needs_inference(0)
    with pytest.raises(ExecutorError, match="reset"):
        ex.add_chunk(*chunk(0))


def test_blend_plain_mean_with_zero_decay() -> None:
    ex = ActionChunkExecutor("blend", open_loop_steps=1, blend_decay=0.0)
    ex.add_chunk(*chunk(0, value=0.0))
    ex.add_chunk(*chunk(1, value=10.0))
    ex.add_chunk(*chunk(2, value=20.0))
    # step 2 is covered by all three: mean of (0+2, 10+2, 20+2)
    np.testing.assert_allclose(ex.action_for(2)[:6], 12.0)
    np.testing.assert_allclose(ex.weights_for(2), [1 / 3] * 3)
    # step 1 only by the first two
    np.testing.assert_allclose(ex.action_for(1)[:6], 6.0)


@pytest.mark.parametrize("prefer", ["older", "newer"])
def test_blend_exponential_weights(prefer: str) -> None:
    m = 0.5
    ex = ActionChunkExecutor("blend", open_loop_steps=1, blend_decay=m, blend_prefer=prefer)
    ex.add_chunk(*chunk(0, value=0.0))
    ex.add_chunk(*chunk(1, value=10.0))
    ex.add_chunk(*chunk(3, value=30.0))
    t = 4
    ages = np.array([4, 3, 1], float)  # oldest chunk first
    w = np.exp((m if prefer == "older" else -m) * ages)
    w /= w.sum()
    np.testing.assert_allclose(ex.weights_for(t), w)
    preds = np.array([0.0, 10.0, 30.0]) + t
    np.testing.assert_allclose(ex.action_for(t)[:6], (w * preds).sum())
    if prefer == "older":
        assert ex.weights_for(t)[0] > ex.weights_for(t)[-1]
    else:
        assert ex.weights_for(t)[0] < ex.weights_for(t)[-1]


def test_blend_drops_chunks_that_no_longer_cover_anything() -> None:
    ex = ActionChunkExecutor("blend", open_loop_steps=4)
    for s in range(0, 40, 4):
        ex.add_chunk(*chunk(s))
    # chunks of 16 started every 4 steps: at most 4 overlap any future step
    assert ex.num_chunks == 4
    assert ex.latest_start == 36
    assert len(ex.weights_for(36)) == 4


def test_blend_uncovered_step_errors() -> None:
    ex = ActionChunkExecutor("blend", open_loop_steps=4)
    ex.add_chunk(*chunk(0))
    with pytest.raises(ExecutorError, match=r"\[0, 16\)"):
        ex.action_for(16)
    assert ex.needs_inference(4)


def test_blend_gripper_binarised() -> None:
    ex = ActionChunkExecutor("blend", open_loop_steps=1, blend_decay=0.0)
    ex.add_chunk(*chunk(0, gripper=1.0))
    ex.add_chunk(*chunk(1, gripper=0.0))
    ex.add_chunk(*chunk(2, gripper=0.0))
    assert ex.action_for(2)[6] == 0.0  # mean 1/3 -> open
    assert ex.action_for(1)[6] == 1.0  # mean 0.5 -> closed (>= threshold)
    ex.add_chunk(*chunk(3, gripper=1.0))
    ex.add_chunk(*chunk(4, gripper=1.0))
    a = ex.action_for(4)  # (1, 0, 0, 1, 1) -> 0.6
    assert a[6] == 1.0
    assert set(np.unique([ex.action_for(t)[6] for t in range(0, 5)])) <= {0.0, 1.0}
    # the pose dims are not binarised
    assert a[0] == pytest.approx(4.0)


def test_blend_gripper_threshold_and_weighting_interact() -> None:
    # older preferred strongly: the old "closed" prediction wins over two newer "open" ones
    ex = ActionChunkExecutor("blend", open_loop_steps=1, blend_decay=2.0, blend_prefer="older")
    ex.add_chunk(*chunk(0, gripper=1.0))
    ex.add_chunk(*chunk(1, gripper=0.0))
    ex.add_chunk(*chunk(2, gripper=0.0))
    assert ex.action_for(2)[6] == 1.0
    ex2 = ActionChunkExecutor("blend", open_loop_steps=1, blend_decay=2.0, blend_prefer="newer")
    for s, g in [(0, 1.0), (1, 0.0), (2, 0.0)]:
        ex2.add_chunk(*chunk(s, gripper=g))
    assert ex2.action_for(2)[6] == 0.0


def test_gripper_index_none_disables_binarisation() -> None:
    ex = ActionChunkExecutor("blend", open_loop_steps=1, blend_decay=0.0, gripper_index=None)
    ex.add_chunk(*chunk(0, gripper=1.0))
    ex.add_chunk(*chunk(1, gripper=0.0))
    assert ex.action_for(1)[6] == pytest.approx(0.5)


def test_add_chunk_validation() -> None:
    ex = ActionChunkExecutor("blend", open_loop_steps=4, chunk_length=L)
    steps, acts = chunk(0)
    with pytest.raises(ExecutorError, match="chunk_length"):
        ex.add_chunk(steps[:8], acts[:8])
    with pytest.raises(ExecutorError, match="consecutive"):
        ex.add_chunk(steps * 2, acts)
    with pytest.raises(ExecutorError):
        ex.add_chunk(steps, acts[:, None])
    bad = acts.copy()
    bad[3, 2] = np.nan
    with pytest.raises(ExecutorError, match="NaN"):
        ex.add_chunk(steps, bad)
    ex.add_chunk(steps, acts)
    with pytest.raises(ExecutorError, match="dims"):
        ex.add_chunk(steps + 1, np.zeros((L, 6)))


def test_add_step_result_duck_typed() -> None:
    class R:
        action_steps, actions = chunk(5, value=1.0)

    ex = ActionChunkExecutor("open_loop", open_loop_steps=3)
    ex.add_step_result(R())
    assert ex.action_for(5)[0] == 6.0


@pytest.mark.parametrize(
    "kwargs",
    [
        {"mode": "bogus"},
        {"open_loop_steps": 0},
        {"open_loop_steps": 17},
        {"blend_decay": -1.0},
        {"blend_prefer": "middle"},
        {"chunk_length": 0},
    ],
)
def test_constructor_validation(kwargs: dict) -> None:
    with pytest.raises(ValueError):
        ActionChunkExecutor(**kwargs)


def test_returned_action_is_a_copy() -> None:
    ex = ActionChunkExecutor("open_loop", open_loop_steps=4)
    ex.add_chunk(*chunk(0, value=3.0))
    a = ex.action_for(0)
    a[:] = -1
    assert ex.action_for(0)[0] == 3.0


def test_an_executor_for_a_server_runs_the_checkpoints_execute_steps() -> None:
    from atlasvla_client._proto import policy_pb2 as pb

    ex = ActionChunkExecutor.for_server(pb.ServerInfo(chunk_length=16, execute_steps=12))
    assert (ex.mode, ex.open_loop_steps, ex.chunk_length) == ("open_loop", 12, 16)
    ex.add_chunk(np.arange(16), np.zeros((16, 7)))
    assert not ex.needs_inference(11) and ex.needs_inference(12)
    older = ActionChunkExecutor.for_server(pb.ServerInfo(chunk_length=16))  # a server that does not say
    assert older.open_loop_steps == 8
    blend = ActionChunkExecutor.for_server(pb.ServerInfo(chunk_length=16, execute_steps=16), "blend", open_loop_steps=2)
    assert (blend.mode, blend.open_loop_steps) == ("blend", 2)
