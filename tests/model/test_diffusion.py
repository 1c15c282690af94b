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
    sch.set_timesteps(m.cfg.ddim_steps, m.cfg.ddim_spacing)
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


def _goal_model(seed: int = 0) -> AtlasVLA:
    torch.manual_seed(seed)
    m = AtlasVLA(get_preset("tiny").replace(subgoal_cond=True)).eval()
    assert m.denoiser.goal is not None
    out = m.denoiser.goal[-1]
    assert isinstance(out, torch.nn.Linear)
    torch.nn.init.normal_(out.weight, std=0.5)  # as if trained: the goal path is live
    return m


def test_the_subgoal_condition_steers_the_conditional_branch_but_never_the_unconditional_one():
    m, other = _goal_model(), _goal_model()
    assert other.subgoal_head is not None
    with torch.no_grad():  # same model, another subgoal head
        for p in other.subgoal_head.parameters():
            p.add_(torch.randn_like(p) * 0.5)
    cond = Conditions(torch.randn(2, 4, 128), torch.randn(2, 4, 128))
    noise = torch.randn(2, 16, 7)
    assert not torch.allclose(m.sample(cond, noise, cfg_scale=1.0), other.sample(cond, noise, cfg_scale=1.0), atol=1e-3)
    # guidance's unconditional branch (scale 0 = that branch alone) gets no goal
    assert torch.allclose(m.sample(cond, noise, cfg_scale=0.0), other.sample(cond, noise, cfg_scale=0.0), atol=1e-6)


def test_the_diffusion_loss_does_not_train_the_subgoal_head_through_the_goal():
    m = _goal_model().train()
    cond = Conditions(torch.randn(3, 4, 128, requires_grad=True), torch.randn(3, 4, 128))
    m.diffusion_loss(cond, torch.rand(3, 16, 7) * 2 - 1).backward()
    assert m.subgoal_head is not None and m.denoiser.goal is not None
    assert all(p.grad is None for p in m.subgoal_head.parameters())
    first = m.denoiser.goal[0]
    assert isinstance(first, torch.nn.Linear)
    assert first.weight.grad is not None and first.weight.grad.abs().sum() > 0


def test_the_denoiser_learns_to_act_on_the_goal_it_is_given():
    """Targets that depend only on the goal (contexts are noise): with the goal path the trained
    sampler follows the goal; zero-initialised, it starts blind to it."""
    from atlasvla.model.dit import ActionDenoiser

    torch.manual_seed(0)
    den = ActionDenoiser(7, 4, 16, 32, 1, 2, goal_dim=3)
    sch = DDIMScheduler(50)
    opt = torch.optim.AdamW(den.parameters(), lr=3e-3)

    def target(g):  # [B, 3] -> chunk [B, 4, 7]: move toward the goal
        a = torch.zeros(g.shape[0], 4, 7)
        a[..., :3] = (0.8 * g)[:, None, :]
        return a

    for _ in range(300):
        g = torch.rand(64, 3) * 2 - 1
        eps = torch.randn(64, 4, 7)
        k = torch.randint(0, 50, (64,))
        pred = den(sch.add_noise(target(g), eps, k), k, torch.randn(64, 2, 16), torch.randn(64, 2, 16), g)
        loss = torch.nn.functional.mse_loss(pred, eps)
        opt.zero_grad()
        loss.backward()
        opt.step()
    g = torch.rand(32, 3) * 2 - 1
    sch.set_timesteps(10)
    a = torch.randn(32, 4, 7)
    with torch.no_grad():
        for k in sch.timesteps.tolist():
            a = sch.step(den(a, torch.full((32,), k), torch.randn(32, 2, 16), torch.randn(32, 2, 16), g), k, a)
    got, want = a[:, 0, :3].flatten(), target(g)[:, 0, :3].flatten()
    assert torch.corrcoef(torch.stack([got, want]))[0, 1] > 0.9
    assert (got - want).abs().mean() < 0.15
