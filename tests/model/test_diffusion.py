"""Eq. 10-11: cosine schedule, DDIM, classifier-free guidance."""
import math

import torch

from atlasvla.model.config import get_preset
from atlasvla.model.network import AtlasVLA, Conditions
from atlasvla.model.scheduler import DDIMScheduler, cosine_alphas_cumprod


def test_cosine_schedule_is_monotone_from_one_to_near_zero():
    abar = cosine_alphas_cumprod(100)
    assert abar[0] > 0.99 and abar[-1] < 1e-3 and (abar[1:] < abar[:-1]).all()
    s = 0.008
    expect = math.cos((50 / 100 + s) / (1 + s) * math.pi / 2) ** 2 / math.cos(s / (1 + s) * math.pi / 2) ** 2
    assert abs(float(abar[49]) - expect) < 1e-2


def test_ddim_with_the_true_noise_recovers_the_clean_sample():
    sch = DDIMScheduler(100)
    sch.set_timesteps(10)
    a0 = torch.rand(2, 16, 7) * 1.6 - 0.8
    eps = torch.randn(2, 16, 7)
    k0 = int(sch.timesteps[0])
    a = sch.add_noise(a0, eps, torch.full((2,), k0))
    for k in sch.timesteps.tolist():
        # the exact eps for the current a given a0
        ab = float(sch.alphas_cumprod[k])
        e = (a - math.sqrt(ab) * a0) / math.sqrt(1 - ab)
        a = sch.step(e, k, a)
    assert torch.allclose(a, a0, atol=1e-4)


def test_set_timesteps_spaces_ten_steps_over_the_schedule():
    sch = DDIMScheduler(100)
    assert sch.set_timesteps(10).tolist() == [90, 80, 70, 60, 50, 40, 30, 20, 10, 0]


def _model_and_cond():
    torch.manual_seed(0)
    m = AtlasVLA(get_preset("tiny")).eval()
    cond = Conditions(torch.randn(2, 4, 128), torch.randn(2, 4, 128))
    return m, cond


def test_ddim_with_a_fixed_noise_is_deterministic():
    m, cond = _model_and_cond()
    noise = torch.randn(2, 16, 7)
    assert torch.equal(m.sample(cond, noise), m.sample(cond, noise))
    assert not torch.allclose(m.sample(cond, noise), m.sample(cond, torch.randn(2, 16, 7)))


def test_cfg_scale_one_equals_the_conditional_branch():
    m, cond = _model_and_cond()
    noise = torch.randn(2, 16, 7)
    sch = DDIMScheduler(m.cfg.train_timesteps)
    sch.set_timesteps(m.cfg.ddim_steps)
    a = noise
    with torch.no_grad():
        for k in sch.timesteps.tolist():
            a = sch.step(m.denoiser(a, torch.full((2,), k), cond.ego, cond.world), k, a)
    assert torch.allclose(m.sample(cond, noise, cfg_scale=1.0), a, atol=1e-6)
    assert not torch.allclose(m.sample(cond, noise, cfg_scale=1.5), a, atol=1e-4)


def test_cfg_guidance_extrapolates_from_the_null_branch():
    m, cond = _model_and_cond()
    noise = torch.randn(2, 16, 7)
    null = m.null_conditions(2)
    # at scale 0 guidance is the unconditional branch alone
    assert torch.allclose(m.sample(cond, noise, cfg_scale=0.0), m.sample(null, noise, cfg_scale=1.0), atol=1e-5)
