"""DDIM timestep spacing (where the reverse process starts) and joint condition dropout (CFG's
unconditional branch in training): Eq. 10-11 options of the action expert."""

import argparse
import math

import numpy as np
import pytest
import torch
import torch.nn as nn

from atlasvla.model.checkpoint import config_from_json, read_config
from atlasvla.model.config import ConfigError, get_preset
from atlasvla.model.network import AtlasVLA, Conditions
from atlasvla.model.policy import DEFAULT_CHECKPOINT, AtlasPolicy
from atlasvla.model.scheduler import SPACINGS, DDIMScheduler, ddim_timesteps

from .conftest import make_obs, make_spec


@pytest.mark.parametrize(
    "spacing, first, second, last",
    [("leading", 90, 80, 0), ("trailing", 99, 89, 9), ("linspace", 99, 88, 0)],
)
def test_set_timesteps_gives_each_spacings_first_and_last_step(spacing, first, second, last):
    ks = DDIMScheduler(100).set_timesteps(10, spacing).tolist()
    assert (ks[0], ks[1], ks[-1]) == (first, second, last)
    assert len(ks) == 10 and all(a > b for a, b in zip(ks, ks[1:]))  # ten distinct steps, descending


def test_one_step_trailing_or_linspace_starts_at_the_last_trained_step():
    assert ddim_timesteps(100, 1, "trailing").tolist() == [99]
    assert ddim_timesteps(100, 1, "linspace").tolist() == [99]
    assert ddim_timesteps(100, 100, "trailing").tolist() == list(range(99, -1, -1))


def test_unknown_spacings_are_refused():
    with pytest.raises(ValueError, match="spacing"):
        ddim_timesteps(100, 10, "middle")
    with pytest.raises(ConfigError, match="ddim_spacing"):
        get_preset("tiny", ddim_spacing="middle")
    with pytest.raises(ConfigError, match="cfg_joint_dropout"):
        get_preset("tiny", cfg_joint_dropout=1.0)


def test_pure_noise_is_the_forward_marginal_at_the_trailing_start_but_not_at_the_leading_one():
    sch = DDIMScheduler(100)
    abar = sch.alphas_cumprod
    trailing_start, leading_start = int(ddim_timesteps(100, 10, "trailing")[0]), int(ddim_timesteps(100, 10)[0])
    # the share of A_t left in a_k: sqrt(abar_k). At k = 99 noise alone is the marginal q(a_k).
    assert math.sqrt(float(abar[trailing_start])) < 1e-3
    assert math.sqrt(float(abar[leading_start])) > 0.1


@pytest.mark.parametrize("spacing", SPACINGS)
def test_ddim_with_the_true_noise_recovers_the_clean_sample_for_every_spacing(spacing):
    sch = DDIMScheduler(100, clip_sample=None)
    sch.set_timesteps(10, spacing)
    g = torch.Generator().manual_seed(0)
    a0 = torch.rand(2, 16, 7, generator=g, dtype=torch.float64) * 1.6 - 0.8
    eps = torch.randn(2, 16, 7, generator=g, dtype=torch.float64)
    ks = sch.timesteps.tolist()
    a = sch.add_noise(a0, eps, torch.full((2,), ks[0]))
    for i, k in enumerate(ks):
        a = sch.step(eps, k, a)  # the noise is constant along a DDIM (eta = 0) path through a0
        if i + 1 < len(ks):  # each step lands on the forward marginal of the next step
            torch.testing.assert_close(a, sch.add_noise(a0, eps, torch.full((2,), ks[i + 1])))
    torch.testing.assert_close(a, a0)


def test_the_first_trailing_step_from_pure_noise_lands_on_the_marginal_at_step_89():
    """From a_99 = sqrt(abar_99) a0 + sqrt(1 - abar_99) eps (indistinguishable from eps) and the true eps,
    one step gives sqrt(abar_89) a0_hat + sqrt(1 - abar_89) eps with a0_hat clipped to [-1, 1]."""
    sch = DDIMScheduler(100)
    sch.set_timesteps(10, "trailing")
    g = torch.Generator().manual_seed(1)
    a0 = torch.rand(4, 16, 7, generator=g, dtype=torch.float64) * 1.6 - 0.8
    eps = torch.randn(4, 16, 7, generator=g, dtype=torch.float64)
    a99 = sch.add_noise(a0, eps, torch.full((4,), 99))
    assert (a99 - eps).abs().max() < 1e-3  # pure noise, to the precision the schedule keeps
    a89 = sch.step(eps, 99, a99)
    torch.testing.assert_close(a89, sch.add_noise(a0, eps, torch.full((4,), 89)), atol=1e-6, rtol=0)


class _RecordingDenoiser(nn.Module):
    """A stand-in denoiser with the call signature only: records what it is called with, predicts 0."""

    def __init__(self) -> None:
        super().__init__()
        self.ks: list[int] = []
        self.calls: list[tuple[torch.Tensor, torch.Tensor]] = []

    def forward(self, a_k, k, c_ego, c_world, goal=None, keep=None):
        self.ks.append(int(k[0]))
        self.calls.append((c_ego.detach().clone(), c_world.detach().clone()))
        return torch.zeros_like(a_k)


def _tiny(**kw) -> AtlasVLA:
    torch.manual_seed(0)
    return AtlasVLA(get_preset("tiny", subgoal_cond=False, **kw))


@pytest.mark.parametrize("spacing, first", [("leading", 90), ("trailing", 99), ("linspace", 99)])
def test_sampling_visits_the_configured_spacing(spacing, first):
    m = _tiny(ddim_spacing=spacing).eval()
    den = m.denoiser
    embedded: list[list[int]] = []  # the timesteps sample embeds, once per chunk, in the order it visits them
    denoised: list[torch.Tensor] = []  # one row of those embeddings per DDIM step
    time_embedding, denoise = den.time_embedding, den.denoise
    den.time_embedding = lambda k: (embedded.append(k.tolist()), time_embedding(k))[1]
    den.denoise = lambda a, t_emb, ctx: (denoised.append(t_emb), denoise(a, t_emb, ctx))[1]
    cond = Conditions(torch.randn(1, 4, 128), torch.randn(1, 4, 128))
    m.sample(cond, torch.randn(1, 16, 7), cfg_scale=1.0)
    assert embedded == [ddim_timesteps(100, 10, spacing).tolist()] and embedded[0][0] == first
    table = time_embedding(torch.tensor(embedded[0]))
    assert len(denoised) == 10 and all(torch.equal(t[0], table[i]) for i, t in enumerate(denoised))


def test_old_checkpoints_keep_leading_spacing_and_independent_dropout_new_ones_get_the_defaults():
    old = config_from_json({"preset": "tiny"})  # a config.json from before the fields existed
    assert old.ddim_spacing == "leading" and old.cfg_joint_dropout == 0.0
    bundled, _ = read_config(DEFAULT_CHECKPOINT)
    assert bundled.ddim_spacing == "leading" and bundled.cfg_joint_dropout == 0.0
    new = config_from_json(get_preset("tiny").to_dict())
    assert new.ddim_spacing == get_preset("tiny").ddim_spacing


def test_a_checkpoint_can_be_sampled_with_another_spacing_at_inference(tmp_path):
    ck = AtlasPolicy.from_preset("tiny", seed=0, ddim_spacing="leading").save(tmp_path / "ck")
    lead = AtlasPolicy.from_checkpoint(ck)
    trail = AtlasPolicy.from_checkpoint(ck, overrides={"ddim_spacing": "trailing"})
    assert trail.config.ddim_spacing == "trailing" and trail.checkpoint_id == lead.checkpoint_id

    def act(p):
        return p.step(p.new_state([make_spec()]), [make_obs(np.random.default_rng(0), 0)]).actions

    assert np.array_equal(act(lead), act(AtlasPolicy.from_checkpoint(ck)))
    assert not np.array_equal(act(lead), act(trail))


def test_the_eval_flag_chooses_the_spacing_of_the_evaluated_policy(tmp_path):
    pytest.importorskip("atlasvla_client")
    from atlasvla.training import evaluate

    ck = AtlasPolicy.from_preset("tiny", seed=0, ddim_spacing="leading").save(tmp_path / "ck")
    p = argparse.ArgumentParser()
    evaluate.add_arguments(p)
    args = p.parse_args(["--task", "pick-place", "--checkpoint", str(ck), "--ddim-spacing", "trailing"])
    client, label = evaluate._make_client(args)
    assert client.policy.config.ddim_spacing == "trailing" and "ddim=trailing" in label
    client, label = evaluate._make_client(p.parse_args(["--task", "pick-place", "--checkpoint", str(ck)]))
    assert client.policy.config.ddim_spacing == "leading" and "ddim" not in label


def test_joint_dropout_drops_both_conditions_together_at_the_configured_rate():
    n = 200_000
    m = _tiny(cond_dropout=0.1, cfg_joint_dropout=0.2)
    drop_e, drop_w = m.condition_dropout(n, torch.Generator().manual_seed(0))
    both = (drop_e & drop_w).float().mean().item()
    only_e = (drop_e & ~drop_w).float().mean().item()
    expect_both = 0.2 + 0.8 * 0.1 * 0.1  # joint, or both independently
    expect_only = 0.8 * 0.1 * 0.9
    tol = lambda p: 5 * math.sqrt(p * (1 - p) / n)  # noqa: E731
    assert abs(both - expect_both) < tol(expect_both), both
    assert abs(only_e - expect_only) < tol(expect_only), only_e
    # independent dropout alone trains the unconditional branch on cond_dropout^2 = 1 % of samples
    e0, w0 = _tiny(cond_dropout=0.1).condition_dropout(n, torch.Generator().manual_seed(0))
    assert abs((e0 & w0).float().mean().item() - 0.01) < tol(0.01)


def test_joint_dropout_alone_replaces_independent_dropout():
    e, w = _tiny(cond_dropout=0.0, cfg_joint_dropout=0.3).condition_dropout(10_000, torch.Generator().manual_seed(2))
    assert torch.equal(e, w) and 0.27 < e.float().mean().item() < 0.33


def test_without_joint_dropout_the_random_stream_is_the_independent_dropout_one():
    """Legacy training draws exactly two uniforms per sample for the dropout, so the noise and diffusion
    steps drawn after it from the same generator are unchanged."""
    m = _tiny(cond_dropout=0.1)
    g = torch.Generator().manual_seed(3)
    e, w = m.condition_dropout(64, g)
    after = torch.rand(5, generator=g)
    ref = torch.Generator().manual_seed(3)
    assert torch.equal(e, torch.rand(64, generator=ref) < 0.1) and torch.equal(w, torch.rand(64, generator=ref) < 0.1)
    assert torch.equal(after, torch.rand(5, generator=ref))


def test_the_denoiser_is_trained_on_both_null_conditions_together_under_joint_dropout():
    m = _tiny(cond_dropout=0.0, cfg_joint_dropout=0.5).train()
    rec = _RecordingDenoiser()
    m.denoiser = rec
    B = 256
    cond = Conditions(torch.randn(B, 4, 128), torch.randn(B, 4, 128))
    m.diffusion_loss(cond, torch.rand(B, 16, 7) * 2 - 1, torch.Generator().manual_seed(0))
    c_ego, c_world = rec.calls[0]
    null_e = (c_ego == m.null_ego[None]).flatten(1).all(1)
    null_w = (c_world == m.null_world[None]).flatten(1).all(1)
    assert torch.equal(null_e, null_w)  # never one without the other
    assert 0.35 < null_e.float().mean().item() < 0.65
    kept = ~null_e
    assert torch.equal(c_ego[kept], cond.ego[kept]) and torch.equal(c_world[kept], cond.world[kept])


def test_noise_scale_zero_samples_the_same_chunk_for_every_episode_seed_and_one_is_the_paper(tmp_path):
    ck = AtlasPolicy.from_preset("tiny", seed=0).save(tmp_path / "ck")

    def act(p, episode_seed):
        spec = make_spec(seed=episode_seed)
        return p.step(p.new_state([spec]), [make_obs(np.random.default_rng(0), 0)]).actions

    paper = AtlasPolicy.from_checkpoint(ck)
    assert paper.config.noise_scale == 1.0
    assert not np.array_equal(act(paper, 1), act(paper, 2))  # N(0, I) noise drawn from the episode's seed
    cold = AtlasPolicy.from_checkpoint(ck, overrides={"noise_scale": 0.0})
    assert np.array_equal(act(cold, 1), act(cold, 2))  # x_K = 0: no noise left to differ by
    half = AtlasPolicy.from_checkpoint(ck, overrides={"noise_scale": 0.5})
    assert not np.array_equal(act(half, 1), act(paper, 1))
    with pytest.raises(ConfigError, match="noise_scale"):
        get_preset("tiny", noise_scale=-0.1)
    assert config_from_json({"preset": "tiny"}).noise_scale == 1.0


def test_the_eval_flags_choose_cfg_and_noise_of_the_evaluated_policy(tmp_path):
    pytest.importorskip("atlasvla_client")
    from atlasvla.training import evaluate

    ck = AtlasPolicy.from_preset("tiny", seed=0).save(tmp_path / "ck")
    p = argparse.ArgumentParser()
    evaluate.add_arguments(p)
    args = p.parse_args(["--task", "pick-place", "--checkpoint", str(ck), "--noise-scale", "0.5", "--cfg-scale", "1"])
    client, label = evaluate._make_client(args)
    assert client.policy.config.noise_scale == 0.5 and client.policy.config.cfg_scale == 1.0
    assert "noise=0.5" in label and "cfg=1" in label
