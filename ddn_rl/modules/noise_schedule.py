"""The forward noising process of a diffusion model and the DDIM update that runs it backwards.

:class:`NoiseSchedule` holds ``ᾱ_t = Π_{s≤t} (1 − β_s)`` for ``t = 0 … N−1`` (``N`` diffusion steps) as
buffers. Training noises a clean sample with :meth:`NoiseSchedule.add_noise`,
``x_t = √ᾱ_t · x_0 + √(1 − ᾱ_t) · ε``. Sampling starts from ``ε ~ N(0, I)`` at the last of
:meth:`NoiseSchedule.jump_times` (``J`` evenly spaced steps, the DDIM "jumps") and takes one
:meth:`NoiseSchedule.ddim_step` per jump: from the network's estimate of ``x_0`` it recovers the
noise ``ε̂ = (x_t − √ᾱ_t x̂_0) / √(1 − ᾱ_t)`` and moves to the earlier step ``s``,
``x_s = √ᾱ_s x̂_0 + √(1 − ᾱ_s − σ²) ε̂ + σ z`` with
``σ = η √((1 − ᾱ_s)/(1 − ᾱ_t)) √(1 − ᾱ_t/ᾱ_s)`` (Song et al., 2021: ``η = 0`` is deterministic given
the starting noise, ``η = 1`` is the ancestral sampler's variance). The last jump goes to "step −1",
``ᾱ = 1``: the result is ``x̂_0`` itself.

Schedules (``kind=``): ``"cosine"`` (Nichol & Dhariwal, 2021: ``ᾱ(t) ∝ cos²((t/N + s)/(1 + s) · π/2)``,
``s = 0.008``, each ``β`` clipped at 0.999; what PDPP uses) or ``"linear"`` (``β`` from 1e-4 to 0.02,
scaled to ``N`` steps as in Ho et al., 2020).

Examples:
    >>> import torch
    >>> schedule = NoiseSchedule(200)
    >>> schedule.jump_times(10).tolist()
    [180, 160, 140, 120, 100, 80, 60, 40, 20, 0]
    >>> x0 = torch.ones(2, 3)
    >>> xt = schedule.add_noise(x0, torch.tensor([0, 199]), torch.zeros(2, 3))
    >>> xt[0, 0].item() > 0.99, xt[1, 0].item() < 0.05   # barely noised at t = 0, almost pure noise at t = N - 1
    (True, True)
    >>> # with the true x_0, DDIM jumps back to it exactly (η = 0)
    >>> back = schedule.ddim_step(xt, x0, torch.tensor([0, 199]), torch.tensor([-1, -1]))
    >>> torch.allclose(back, x0, atol=1e-5)
    True
"""

from __future__ import annotations

import math

import torch
from torch import nn

__all__ = ["NoiseSchedule", "SCHEDULES"]

#: the schedules :class:`NoiseSchedule` offers
SCHEDULES = ("cosine", "linear")


def _cosine_alphas_cumprod(steps: int, offset: float = 0.008) -> torch.Tensor:
    """``ᾱ_t`` of the cosine schedule, ``t = 0 … steps − 1``, with each ``β`` clipped at 0.999."""
    grid = torch.arange(steps + 1, dtype=torch.float64) / steps
    f = torch.cos((grid + offset) / (1 + offset) * math.pi / 2) ** 2
    betas = (1 - f[1:] / f[:-1]).clamp(0.0, 0.999)
    return torch.cumprod(1 - betas, 0)


def _linear_alphas_cumprod(steps: int) -> torch.Tensor:
    scale = 1000.0 / steps  # Ho et al.'s 1e-4 ... 0.02 are for 1000 steps
    betas = torch.linspace(1e-4 * scale, min(0.02 * scale, 0.999), steps, dtype=torch.float64)
    return torch.cumprod(1 - betas, 0)


class NoiseSchedule(nn.Module):
    """``ᾱ_t`` of ``steps`` diffusion steps (buffers), forward noising and the DDIM update (module docstring)."""

    def __init__(self, steps: int = 200, kind: str = "cosine"):
        super().__init__()
        if isinstance(steps, bool) or not isinstance(steps, int) or steps < 2:
            raise ValueError(f"diffusion steps must be an integer >= 2, got {steps!r}")
        if kind not in SCHEDULES:
            raise ValueError(f"schedule: {kind!r} is not one of {list(SCHEDULES)}")
        self.steps = steps
        self.kind = kind
        cumprod = _cosine_alphas_cumprod(steps) if kind == "cosine" else _linear_alphas_cumprod(steps)
        self.register_buffer("alphas_cumprod", cumprod.float(), persistent=False)

    def alpha_bar(self, t: torch.Tensor) -> torch.Tensor:
        """``ᾱ_t`` for integer steps ``t`` (any shape); ``t = −1`` (before the first step) gives 1."""
        t = t.long()
        padded = torch.cat([self.alphas_cumprod.new_ones(1), self.alphas_cumprod])
        return padded[t + 1]

    @staticmethod
    def _per_sample(value: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
        return value.reshape(value.shape[0], *([1] * (like.ndim - 1)))

    def add_noise(self, x0: torch.Tensor, t: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
        """``x_t = √ᾱ_t · x_0 + √(1 − ᾱ_t) · noise`` for a batch (``t [B]``, ``x0 [B, ...]``)."""
        a = self._per_sample(self.alpha_bar(t), x0)
        return a.sqrt() * x0 + (1 - a).sqrt() * noise

    def jump_times(self, jumps: int) -> torch.Tensor:
        """The ``jumps`` steps DDIM visits, last first: ``N − N/J, …, N/J, 0`` (``N`` divisible or not)."""
        if isinstance(jumps, bool) or not isinstance(jumps, int) or not 1 <= jumps <= self.steps:
            raise ValueError(f"sampling steps must be an integer in [1, {self.steps}], got {jumps!r}")
        times = (torch.arange(jumps, dtype=torch.float64) * (self.steps / jumps)).floor().long()
        return times.flip(0)

    def ddim_step(
        self,
        x_t: torch.Tensor,
        x0_estimate: torch.Tensor,
        t: torch.Tensor,
        t_prev: torch.Tensor,
        eta: float = 0.0,
        noise: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """One DDIM move from step ``t`` to the earlier ``t_prev`` (``−1``: the clean sample), given ``x̂_0``."""
        a_t = self._per_sample(self.alpha_bar(t), x_t)
        a_prev = self._per_sample(self.alpha_bar(t_prev), x_t)
        eps = (x_t - a_t.sqrt() * x0_estimate) / (1 - a_t).clamp_min(1e-12).sqrt()
        sigma = eta * ((1 - a_prev) / (1 - a_t).clamp_min(1e-12)).sqrt() * (1 - a_t / a_prev).clamp_min(0).sqrt()
        out = a_prev.sqrt() * x0_estimate + (1 - a_prev - sigma**2).clamp_min(0).sqrt() * eps
        if eta > 0:
            if noise is None:
                raise ValueError("ddim_step: eta > 0 needs the noise to add")
            out = out + sigma * noise
        return out
