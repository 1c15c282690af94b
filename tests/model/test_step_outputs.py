"""The bundled checkpoint's actions for fixed inputs are those recorded in data/, whatever the implementation
of the step (float noise aside), and the inference kernels compute what the modules define."""

from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from atlasvla.model.config import get_preset
from atlasvla.model.dit import ActionDenoiser
from atlasvla.model.layers import Attention, FixedContext, GELUTanh, Linear, gelu_tanh
from atlasvla.model.network import AtlasVLA, Conditions, guided_ddim
from atlasvla.model.policy import DEFAULT_CHECKPOINT, AtlasPolicy

from .conftest import make_obs, make_spec

RECORDED = Path(__file__).parent / "data" / "bundled_rollout_actions.npy"
STEPS, EPISODES = 6, 3
# the sampling options the recording was made with (the bundled config's until it shipped with guidance 1 and
# initial noise 0.5; those shape no weights, so the recording still pins every computation of the step)
RECORDED_SAMPLING = {"cfg_scale": 1.5, "noise_scale": 1.0}


def rollout(policy) -> np.ndarray:
    """Three episodes stepped together for STEPS steps (the last one sends no depth, so the learned depth
    head runs) -> their actions, float32 [STEPS, EPISODES, chunk, 7]."""
    rng = np.random.default_rng(7)
    state = policy.new_state([make_spec(seed=s, instruction=f"task {s}") for s in range(EPISODES)])
    actions = []
    for t in range(STEPS):
        obs = [make_obs(rng, t, depth=i < EPISODES - 1) for i in range(EPISODES)]
        out = policy.step(state, obs)
        state = out.state
        actions.append(out.actions)
    return np.stack(actions)


def test_the_bundled_checkpoint_acts_as_recorded():
    want = np.load(RECORDED, allow_pickle=False)
    got = rollout(AtlasPolicy.from_checkpoint(DEFAULT_CHECKPOINT, overrides=RECORDED_SAMPLING))
    assert got.shape == want.shape
    np.testing.assert_allclose(got[..., :6], want[..., :6], rtol=0, atol=1e-5)
    assert np.array_equal(got[..., 6], want[..., 6])
    shipped = rollout(AtlasPolicy.default())  # the shipped options sample other chunks from the same memories
    assert shipped.shape == want.shape and not np.allclose(shipped[..., :6], want[..., :6], atol=1e-3)


def _conditions(B: int, seed: int = 0) -> Conditions:
    g = torch.Generator().manual_seed(seed)
    return Conditions(torch.randn(B, 4, 128, generator=g), torch.randn(B, 4, 128, generator=g))


@pytest.mark.parametrize("overrides", [{}, {"no_world_cond": True}, {"subgoal_cond": False}])
def test_the_prepared_denoiser_computes_what_its_forward_does(overrides):
    torch.manual_seed(0)
    m = AtlasVLA(get_preset("tiny", **overrides)).eval()
    d = m.denoiser
    assert isinstance(d, ActionDenoiser)
    B = 5
    cond = _conditions(B)
    a_k, k = torch.randn(B, 16, 7), torch.tensor([90, 50, 50, 10, 0])
    goal = torch.randn(B, 3) if d.goal is not None else None
    keep = torch.tensor([1.0, 0.0, 1.0, 1.0, 0.0])
    with torch.no_grad():
        want = d(a_k, k, cond.ego, cond.world, goal, keep)
        got = d.denoise(a_k, d.time_embedding(k), d.prepare(cond.ego, cond.world, goal, keep))
    torch.testing.assert_close(got, want, rtol=1e-4, atol=1e-5)


def test_sampling_with_the_prepared_denoiser_equals_calling_it_each_step():
    """`AtlasVLA.sample` prepares the conditions' share once per chunk; the DDIM loop over plain forward calls
    (what the exported per-step `denoiser` part is, and what a runtime's fallback loop runs) gives the same chunk."""
    torch.manual_seed(0)
    m = AtlasVLA(get_preset("tiny")).eval()
    cond, noise = _conditions(3), torch.randn(3, 16, 7)
    prepared = m.sample(cond, noise)
    s = m.cfg.cfg_scale
    c_ego, c_world, goal, keep = m.guidance_inputs(cond, s)

    def each_step(x: torch.Tensor, i: int, k: int) -> torch.Tensor:
        return m.denoiser(x, torch.full((x.shape[0],), k), c_ego, c_world, goal, keep)

    with torch.no_grad():
        called = guided_ddim(each_step, noise, m.inference_scheduler(), s)
    torch.testing.assert_close(prepared, called, rtol=1e-4, atol=1e-5)


def test_a_fixed_context_is_the_attention_over_that_context():
    torch.manual_seed(0)
    attn = Attention(64, 4)
    x, ctx = torch.randn(3, 16, 64), torch.randn(3, 5, 64)
    with torch.no_grad():
        torch.testing.assert_close(FixedContext.of(attn, ctx)(x), attn(x, ctx), rtol=1e-4, atol=1e-5)


def test_the_inference_kernels_match_the_modules_and_follow_weight_updates():
    torch.manual_seed(0)
    lin, x = Linear(32, 48), torch.randn(2, 7, 32)
    with torch.no_grad():
        torch.testing.assert_close(lin(x), F.linear(x, lin.weight, lin.bias))
        lin.weight.mul_(2.0)  # in place, as an optimizer step: the kept transposed copy follows
        torch.testing.assert_close(lin(x), F.linear(x, lin.weight, lin.bias))
        lin.load_state_dict({"weight": torch.randn(48, 32), "bias": torch.randn(48)})
        torch.testing.assert_close(lin(x), F.linear(x, lin.weight, lin.bias))
    attn = Attention(32, 4)
    with torch.no_grad():
        before = attn(x)
        attn.k.weight.add_(0.5)
        after = attn(x)
    assert not torch.allclose(before, after)
    q, k, v = (F.linear(x, p.weight, p.bias).view(2, 7, 4, 8).transpose(1, 2) for p in (attn.q, attn.k, attn.v))
    ref = attn.out(F.scaled_dot_product_attention(q, k, v).transpose(1, 2).reshape(2, 7, 32))
    torch.testing.assert_close(after, ref, rtol=1e-4, atol=1e-5)
    u = torch.linspace(-12, 12, 4001)
    torch.testing.assert_close(gelu_tanh(u), F.gelu(u, approximate="tanh"), rtol=1e-5, atol=1e-6)
    with torch.no_grad():
        torch.testing.assert_close(GELUTanh()(u), F.gelu(u, approximate="tanh"), rtol=1e-5, atol=1e-6)


def test_training_still_gets_gradients_through_the_plain_modules():
    torch.manual_seed(0)
    lin, act = Linear(8, 8), GELUTanh()
    act(lin(torch.randn(4, 8))).sum().backward()
    assert lin.weight.grad is not None and lin.weight.grad.abs().sum() > 0
