"""The diffusion head's noise schedule: DDPM training pairs and deterministic DDIM sampling.

Written out rather than taken from ``diffusers``: its schedulers would add a 63 MB package
(with requests and more) for the dozen lines of standard formulas below.

- Cosine schedule (Nichol & Dhariwal 2021, diffusers' "squaredcos_cap_v2", the one Diffusion
  Policy uses for actions): f(s) = cos^2((s + 0.008) / 1.008 * pi / 2),
  beta_t = min(1 - f((t + 1) / T) / f(t / T), 0.999) and alpha_bar_t = prod_{i <= t} (1 - beta_i)
  for the T training timesteps t = 0 .. T - 1.
- Training (Ho et al. 2020): x_t = sqrt(alpha_bar_t) x_0 + sqrt(1 - alpha_bar_t) eps, and the
  network predicts eps.
- Sampling (Song et al. 2021, eta = 0): with x_0^ = (x_t - sqrt(1 - a_t) eps^) / sqrt(a_t),
  x_s = sqrt(a_s) x_0^ + sqrt(1 - a_s) eps^, over S timesteps spaced "trailing" from T - 1
  (Lin et al. 2024: the first step starts from the noisiest timestep), the last step to
  alpha_bar = 1, which returns x_0^.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable

import torch


def cosine_alpha_bar(steps: int) -> torch.Tensor:
    """alpha_bar_t of the cosine schedule, (steps,) float64, decreasing from ~1 towards 0."""

    def f(s):
        return math.cos((s + 0.008) / 1.008 * math.pi / 2) ** 2

    betas = torch.tensor(
        [min(1 - f((t + 1) / steps) / f(t / steps), 0.999) for t in range(steps)],
        dtype=torch.float64,
    )
    return torch.cumprod(1 - betas, dim=0)


class DDIMSchedule:
    """The schedule of ``steps`` training timesteps; tensors in float32 on the CPU."""

    def __init__(self, steps: int):
        if steps < 1:
            raise ValueError(f"steps: must be >= 1, got {steps}")
        self.steps = steps
        self.alpha_bar = cosine_alpha_bar(steps).float()

    def add_noise(self, x0: torch.Tensor, noise: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """x_t for clean samples (B, ...) at integer timesteps t (B,)."""
        a = self.alpha_bar.to(x0.device)[t].view(-1, *[1] * (x0.dim() - 1))
        return a.sqrt() * x0 + (1 - a).sqrt() * noise

    def timesteps(self, inference_steps: int) -> list[int]:
        """The S sampling timesteps, trailing: [T - 1, ..., T / S - 1], then -1 for x_0."""
        if not 1 <= inference_steps <= self.steps:
            raise ValueError(f"inference_steps: must be in 1..{self.steps}, got {inference_steps}")
        spaced = torch.linspace(self.steps, 0, inference_steps + 1, dtype=torch.float64)
        return [int(t) - 1 for t in spaced.round()]

    @torch.no_grad()
    def sample(
        self,
        predict_noise: Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
        noise: torch.Tensor,
        inference_steps: int,
        clip: float | None = 1.0,
    ) -> torch.Tensor:
        """Deterministic DDIM from ``noise`` (B, ...) x_T; ``predict_noise(x_t, t (B,))`` -> eps^.

        ``clip`` bounds each x_0^ to [-clip, clip] (the data's range; None: unbounded), as
        diffusers' ``clip_sample`` does; eps^ is used as predicted."""
        x = noise.float()
        ts = self.timesteps(inference_steps)
        alpha_bar = self.alpha_bar.to(x.device)
        one = torch.ones((), device=x.device)
        for t, s in itertools.pairwise(ts):
            a, a_next = alpha_bar[t], alpha_bar[s] if s >= 0 else one
            eps = predict_noise(x, torch.full((len(x),), t, device=x.device)).float()
            x0 = (x - (1 - a).sqrt() * eps) / a.sqrt()
            if clip is not None:
                x0 = x0.clamp(-clip, clip)
            x = a_next.sqrt() * x0 + (1 - a_next).sqrt() * eps
        return x
