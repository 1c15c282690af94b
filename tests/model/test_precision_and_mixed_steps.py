"""Serving options of one policy step: bfloat16 perception, and sampling for only some episodes of a batch."""

from dataclasses import fields

import numpy as np
import pytest
import torch

from atlasvla.model.network import COMPUTE_MODULES
from atlasvla.model.policy import DEFAULT_CHECKPOINT, AtlasPolicy, PolicyState

from .conftest import make_obs, make_spec


@pytest.fixture(scope="module")
def policy():
    return AtlasPolicy.default()


def _warm(policy, seeds, steps=6):
    rng = np.random.default_rng(3)
    state = policy.new_state([make_spec(s) for s in seeds])
    with torch.inference_mode():
        for t in range(steps):
            state = policy.step(state, [make_obs(rng, t) for _ in seeds]).state
    return state, [make_obs(rng, steps) for _ in seeds]


def test_bfloat16_keeps_the_geometry_and_memories_float32_and_the_actions_close(policy):
    low_policy = AtlasPolicy.from_checkpoint(DEFAULT_CHECKPOINT, precision="bfloat16")
    assert low_policy.precision == "bfloat16" and low_policy.checkpoint_id == policy.checkpoint_id
    state, obs = _warm(policy, (1, 2))
    with torch.inference_mode():
        ref = policy.step(state, obs)
        low = low_policy.step(state, obs)
    w_ref, w_low = ref.state.memory.world, low.state.memory.world
    for name in ("key", "weight", "centroid", "anchored", "last_seen"):  # voxels, confidences, positions: float32
        assert torch.equal(getattr(w_ref, name), getattr(w_low, name)), name
    assert w_low.feat.dtype == torch.float32 and low.state.memory.ego.entries.dtype == torch.float32
    rel = (w_low.feat - w_ref.feat).norm() / w_ref.feat.norm()
    assert 0 < rel < 0.05  # bfloat16 did run, and stayed close
    assert np.abs(low.actions - ref.actions).max() < 0.02
    assert not np.array_equal(low.actions, ref.actions)


def test_bfloat16_stores_one_copy_of_the_compute_modules_weights_and_float32_elsewhere():
    low = AtlasPolicy.from_checkpoint(DEFAULT_CHECKPOINT, precision="bfloat16")
    m = low.model
    for name, t in m.state_dict().items():
        if not t.is_floating_point():
            continue
        want = torch.bfloat16 if name.split(".")[0] in COMPUTE_MODULES else torch.float32
        assert t.dtype == want, name
    assert m.uv.dtype == torch.float32  # buffers (patch centres) stay float32
    state, obs = _warm(low, (1,), steps=2)
    with torch.inference_mode():
        low.step(state, obs)
    kept = [n for n, mod in m.named_modules() if any(k in mod.__dict__ for k in ("_weight_t", "_qkv_t"))]
    assert kept == [] or all(not n.startswith(COMPUTE_MODULES) for n in kept)  # no second copy of those weights
    bytes_fp32 = AtlasPolicy.default().weight_bytes
    assert low.weight_bytes < 0.6 * bytes_fp32


def test_an_unknown_precision_is_refused(policy):
    with pytest.raises(ValueError, match="precision"):
        policy.set_precision("float8")


def test_sampling_some_episodes_of_a_batch_gives_them_their_chunks_and_every_episode_its_memory(policy):
    seeds = (4, 5, 6)
    state, obs = _warm(policy, seeds)
    with torch.inference_mode():
        mixed = policy.step(state, obs, sample=[False, True, False])
        full = policy.step(state, obs, sample=True)
        alone = policy.step(state.select(slice(1, 2)), obs[1:2])
    assert mixed.sampled.tolist() == [False, True, False]
    assert mixed.actions.shape == full.actions.shape
    np.testing.assert_allclose(mixed.actions[1], alone.actions[0], atol=1e-5, rtol=0)
    assert not mixed.actions[[0, 2]].any()
    for part in ("world", "ego"):
        a, b = getattr(mixed.state.memory, part), getattr(full.state.memory, part)
        for f in fields(a):
            assert torch.equal(getattr(a, f.name), getattr(b, f.name)), (part, f.name)
    none = policy.step(state, obs, sample=False)
    assert none.actions.shape == (3, 0, 7) and not none.sampled.any()
    with pytest.raises(ValueError, match="flags"):
        policy.step(state, obs, sample=[True, False])
    assert isinstance(mixed.state, PolicyState)
