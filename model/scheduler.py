"""Noise scheduler for the action expert: cosine schedule, epsilon-prediction, DDIM sampling.

The denoiser network knows nothing about diffusion; this module owns the schedule (Appendix,
"Loss Function"):
  forward:  a_k = sqrt(abar_k) A_t + sqrt(1 - abar_k) eps,   eps ~ N(0, I)       (training)
  reverse:  DDIM (eta = 0) over `ddim_steps` of the K training steps               (inference)
with abar_k the cosine schedule of Nichol & Dhariwal (2021).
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


class DDIMScheduler:
    def __init__(self, train_timesteps: int = 100, clip_sample: float | None = 1.0) -> None:
        self.K = train_timesteps
        self.alphas_cumprod = cosine_alphas_cumprod(train_timesteps)  # abar_k, float64 [K]
        self.clip_sample = clip_sample
        self.timesteps = torch.arange(train_timesteps - 1, -1, -1)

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
    def set_timesteps(self, n: int) -> torch.Tensor:
        """Evenly spaced ("leading") subset of n steps, descending, e.g. K=100, n=10: 90, 80, ..., 0."""
        if not 1 <= n <= self.K:
            raise ValueError(f"ddim steps must be in [1, {self.K}], got {n}")
        ratio = self.K // n
        self.timesteps = (torch.arange(n) * ratio).flip(0)
        self._ratio = ratio
        return self.timesteps

    def step(self, eps: torch.Tensor, k: int, a_k: torch.Tensor) -> torch.Tensor:
        """One DDIM (eta = 0) update a_k -> a_{k - K/n}:
        a0_hat = (a_k - sqrt(1 - abar_k) eps) / sqrt(abar_k)      (clipped to [-c, c])
        a_prev = sqrt(abar_prev) a0_hat + sqrt(1 - abar_prev) eps_hat
        """
        abar = float(self.alphas_cumprod[k])
        prev = k - self._ratio
        abar_prev = float(self.alphas_cumprod[prev]) if prev >= 0 else 1.0
        a0 = (a_k - math.sqrt(1 - abar) * eps) / math.sqrt(abar)
        if self.clip_sample is not None:
            a0 = a0.clamp(-self.clip_sample, self.clip_sample)
            eps = (a_k - math.sqrt(abar) * a0) / math.sqrt(1 - abar)
        return math.sqrt(abar_prev) * a0 + math.sqrt(1 - abar_prev) * eps
