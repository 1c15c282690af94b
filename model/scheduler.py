"""Noise scheduler for the action expert: cosine schedule, epsilon-prediction, DDIM sampling.

The denoiser network knows nothing about diffusion; this module owns the schedule (Appendix,
"Loss Function"):
  forward:  a_k = sqrt(abar_k) A_t + sqrt(1 - abar_k) eps,   eps ~ N(0, I)       (training)
  reverse:  DDIM (eta = 0) over `ddim_steps` of the K training steps               (inference)
with abar_k the cosine schedule of Nichol & Dhariwal (2021).

Which n of the K steps the reverse process visits is the timestep spacing (`SPACINGS`; Lin et al. 2024,
"Common Diffusion Noise Schedules and Sample Steps are Flawed", Table 2), e.g. K = 100, n = 10:
  leading   90, 80, ..., 0    k_i = (n-1-i) floor(K/n); starts at abar_90 = 0.0195, not at pure noise
  trailing  99, 89, ..., 9    k_i = round(K - i K/n) - 1; starts at the last trained step K-1
  linspace  99, 88, ..., 0    k_i = round((K-1)(1 - i/(n-1))); from K-1 down to 0
Sampling starts from pure noise a ~ N(0, I), which is the forward marginal q(a_k) only where abar_k ~ 0:
at k = K-1 (abar_99 = 2.4e-7) it is; at k = 90 the marginal still holds sqrt(abar) = 14 % of A_t.
"""

from __future__ import annotations

import math

import torch


def cosine_alphas_cumprod(K: int, s: float = 0.008) -> torch.Tensor:
    """abar_k for k = 0..K-1 (float64 [K]); betas clipped at 0.999 as in improved DDPM."""
    t = torch.arange(K + 1, dtype=torch.float64) / K
    f = torch.cos((t + s) / (1 + s) * math.pi / 2) ** 2
    abar = f / f[0]
    betas = (1 - abar[1:] / abar[:-1]).clamp(max=0.999)
    return torch.cumprod(1 - betas, dim=0)


SPACINGS: tuple[str, ...] = ("leading", "trailing", "linspace")


def ddim_timesteps(K: int, n: int, spacing: str = "leading") -> torch.Tensor:
    """The n of the K training steps the reverse process visits, descending (int64 [n]); see `SPACINGS`."""
    return torch.tensor(_ddim_steps(K, n, spacing), dtype=torch.long)


def _ddim_steps(K: int, n: int, spacing: str) -> list[int]:
    if not 1 <= n <= K:
        raise ValueError(f"ddim steps must be in [1, {K}], got {n}")
    if spacing == "leading":
        ks = [i * (K // n) for i in range(n)][::-1]
    elif spacing == "trailing":
        ks = [round(K - i * K / n) - 1 for i in range(n)]
    elif spacing == "linspace":
        ks = [K - 1] if n == 1 else [round((K - 1) * (1 - i / (n - 1))) for i in range(n)]
    else:
        raise ValueError(f"unknown timestep spacing {spacing!r}; choose from {list(SPACINGS)}")
    return ks


class DDIMScheduler:
    def __init__(self, train_timesteps: int = 100, clip_sample: float | None = 1.0) -> None:
        self.K = train_timesteps
        self.alphas_cumprod = cosine_alphas_cumprod(train_timesteps)  # abar_k, float64 [K]
        self.clip_sample = clip_sample
        self._use(list(range(train_timesteps - 1, -1, -1)))

    def _use(self, ks: list[int]) -> None:
        self.timesteps = torch.tensor(ks, dtype=torch.long)
        self._prev = {k: (ks[i + 1] if i + 1 < len(ks) else -1) for i, k in enumerate(ks)}  # k -> next k, -1 = done

    # ---- training ------------------------------------------------------------------------
    def add_noise(self, a0: torch.Tensor, eps: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
        """a_k = sqrt(abar_k) a0 + sqrt(1 - abar_k) eps; a0, eps [B, ...], k int64 [B]."""
        abar = self.alphas_cumprod.to(a0.device)[k].to(a0.dtype).view(-1, *([1] * (a0.dim() - 1)))
        return abar.sqrt() * a0 + (1 - abar).sqrt() * eps

    def sample_timesteps(
        self, n: int, generator: torch.Generator | None = None, device: torch.device | str = "cpu"
    ) -> torch.Tensor:
        return torch.randint(0, self.K, (n,), generator=generator).to(device)

    # ---- inference -----------------------------------------------------------------------
    def set_timesteps(self, n: int, spacing: str = "leading") -> torch.Tensor:
        """Visit n of the K steps, descending, spaced by `spacing` (`ddim_timesteps`), e.g. K=100, n=10,
        leading: 90, 80, ..., 0; trailing: 99, 89, ..., 9."""
        self._use(_ddim_steps(self.K, n, spacing))
        return self.timesteps

    def step(self, eps: torch.Tensor, k: int, a_k: torch.Tensor) -> torch.Tensor:
        """One DDIM (eta = 0) update a_k -> a_prev, prev the next step of `timesteps` (-1 after the last):
        a0_hat = (a_k - sqrt(1 - abar_k) eps) / sqrt(abar_k)      (clipped to [-c, c])
        a_prev = sqrt(abar_prev) a0_hat + sqrt(1 - abar_prev) eps_hat,   abar_{-1} = 1
        """
        abar = float(self.alphas_cumprod[k])
        prev = self._prev[k]
        abar_prev = float(self.alphas_cumprod[prev]) if prev >= 0 else 1.0
        a0 = (a_k - math.sqrt(1 - abar) * eps) / math.sqrt(abar)
        if self.clip_sample is not None:
            a0 = a0.clamp(-self.clip_sample, self.clip_sample)
            eps = (a_k - math.sqrt(abar) * a0) / math.sqrt(1 - abar)
        return math.sqrt(abar_prev) * a0 + math.sqrt(1 - abar_prev) * eps
