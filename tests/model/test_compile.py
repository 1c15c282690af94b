"""`--compile`: the DDIM loop's denoiser call under torch.compile (inductor on the CPU here; CUDA graphs on a GPU)
gives the eager loop's actions, and runs the compiled graph."""

import numpy as np
import pytest
import torch

from atlasvla.model.policy import AtlasPolicy

from .conftest import make_obs, make_spec

pytestmark = pytest.mark.slow(seconds=33)


def _chunks(policy, steps=3):
    rng = np.random.default_rng(0)
    state = policy.new_state([make_spec(1), make_spec(2)])
    out = []
    with torch.inference_mode():
        for t in range(steps):
            r = policy.step(state, [make_obs(rng, t), make_obs(rng, t)])
            state = r.state
            out.append(r.actions)
    return out


def test_the_compiled_ddim_loop_gives_the_eager_actions():
    from torch._dynamo.utils import counters

    eager = _chunks(AtlasPolicy.default())
    torch._dynamo.reset()
    counters.clear()
    compiled = _chunks(AtlasPolicy.default().compile())
    assert counters["stats"]["unique_graphs"] >= 1  # the denoiser ran as a compiled graph
    for a, b in zip(eager, compiled):
        np.testing.assert_allclose(a, b, atol=2e-5)


def test_only_the_torch_denoiser_compiles():
    policy = AtlasPolicy.default()
    policy.model.denoiser = torch.nn.Identity()
    with pytest.raises(TypeError, match="torch denoiser"):
        policy.compile()
