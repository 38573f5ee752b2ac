"""A 1-D temporal U-Net: the denoiser of the diffusion planner, over a plan's ``T`` steps.

The sequence is ``[B, C, T]`` (channels first, as ``nn.Conv1d`` wants it): ``T`` plan steps, each with
``C`` channels. :class:`TemporalUNet` reads two inputs:

- ``x [B, C_x, T]``, the noisy part (the action channels of a plan), which changes at every denoising
  step, and
- the conditioning features ``[B, H, T]`` from :meth:`TemporalUNet.encode_condition` (its input
  ``[B, C_c, T]``: task and observations, fixed over a whole sampling run).

The input layer is one convolution of the concatenated ``[x, condition]`` channels, written as the sum of
a convolution of ``x`` and one of the condition, so the condition's share is computed once per query and
reused by every denoising step and every sampled plan (the observation channels are thousands wide; the
action channels about a hundred). Then the U-Net on ``H`` hidden channels: ``len(dim_mults)`` levels
down, each two :class:`ResidualTemporalBlock` (two convolutions with GroupNorm and Mish, the diffusion
step's embedding added after the first) widening the channels to ``H · mult``; two blocks in the middle;
the levels back up, each reading the concatenation of the path and the skip connection of its level; a
final convolution to ``C_out`` channels. The diffusion step enters through a sinusoidal embedding and an
MLP. Every convolution keeps the length (kernel ``k``, padding ``k // 2``): plans are 1 to a few steps
long, too short to halve, so levels differ in width, not in temporal resolution (PDPP's U-Net shrinks the
length by one per level instead; that needs ``T`` > the number of levels).

Examples:
    >>> import torch
    >>> net = TemporalUNet(x_channels=5, condition_channels=7, out_channels=5, hidden_dim=16, dim_mults=(1, 2))
    >>> cond = net.encode_condition(torch.randn(3, 7, 4))
    >>> out = net(torch.randn(3, 5, 4), torch.tensor([0, 10, 199]), cond)
    >>> out.shape
    torch.Size([3, 5, 4])
    >>> net(torch.randn(6, 5, 1), torch.zeros(6), net.encode_condition(torch.randn(6, 7, 1))).shape  # any length
    torch.Size([6, 5, 1])
"""

from __future__ import annotations

import math
from typing import Sequence

import torch
from torch import nn

__all__ = ["ResidualTemporalBlock", "SinusoidalEmbedding", "TemporalUNet"]


class SinusoidalEmbedding(nn.Module):
    """``t [B] -> [B, dim]``: sines and cosines of ``t`` at ``dim / 2`` geometric frequencies (1 … 1e-4)."""

    def __init__(self, dim: int):
        super().__init__()
        if dim < 2 or dim % 2:
            raise ValueError(f"the step embedding width must be even and >= 2, got {dim}")
        self.dim = dim

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        half = self.dim // 2
        freqs = torch.exp(-math.log(10000.0) * torch.arange(half, device=t.device, dtype=torch.float32) / max(half - 1, 1))
        angles = t.float()[:, None] * freqs[None]
        return torch.cat([angles.sin(), angles.cos()], -1)


def _groups(channels: int, wanted: int = 8) -> int:
    """The largest group count <= ``wanted`` that divides ``channels`` (GroupNorm's requirement)."""
    return math.gcd(channels, wanted)


class _ConvNormAct(nn.Sequential):
    def __init__(self, in_channels: int, out_channels: int, kernel_size: int):
        super().__init__(
            nn.Conv1d(in_channels, out_channels, kernel_size, padding=kernel_size // 2),
            nn.GroupNorm(_groups(out_channels), out_channels),
            nn.Mish(),
        )


class ResidualTemporalBlock(nn.Module):
    """Two length-preserving convolutions (GroupNorm, Mish), the step embedding added between, plus a skip."""

    def __init__(self, in_channels: int, out_channels: int, embedding_dim: int, kernel_size: int = 3):
        super().__init__()
        self.first = _ConvNormAct(in_channels, out_channels, kernel_size)
        self.second = _ConvNormAct(out_channels, out_channels, kernel_size)
        self.step_projection = nn.Sequential(nn.Mish(), nn.Linear(embedding_dim, out_channels))
        self.skip = nn.Conv1d(in_channels, out_channels, 1) if in_channels != out_channels else nn.Identity()

    def forward(self, x: torch.Tensor, step_embedding: torch.Tensor) -> torch.Tensor:
        h = self.first(x) + self.step_projection(step_embedding)[:, :, None]
        return self.second(h) + self.skip(x)


class TemporalUNet(nn.Module):
    """The denoiser ``(x [B, C_x, T], t [B], condition features [B, H, T]) -> [B, C_out, T]`` (module docstring).

    Args:
        x_channels: channels of the noisy input (the actions).
        condition_channels: channels of the conditioning sequence (task, observations); 0 for none.
        out_channels: channels of the output (the estimate of the clean actions).
        hidden_dim: ``H``, the width of the first level (and of the step embedding).
        dim_mults: the width of each level as a multiple of ``H``.
        kernel_size: the temporal kernel of every convolution (odd).
    """

    def __init__(
        self,
        x_channels: int,
        condition_channels: int,
        out_channels: int,
        hidden_dim: int = 128,
        dim_mults: Sequence[int] = (1, 2, 4),
        kernel_size: int = 3,
    ):
        super().__init__()
        dim_mults = [int(m) for m in dim_mults]
        if not dim_mults or any(m < 1 for m in dim_mults):
            raise ValueError(f"dim_mults must be a non-empty list of positive integers, got {dim_mults}")
        if kernel_size < 1 or kernel_size % 2 == 0:
            raise ValueError(f"kernel_size must be odd and positive, got {kernel_size}")
        if hidden_dim < 2 or hidden_dim % 2:
            raise ValueError(f"hidden_dim must be even and >= 2, got {hidden_dim}")
        self.x_channels, self.condition_channels = int(x_channels), int(condition_channels)
        pad = kernel_size // 2
        self.input_x = nn.Conv1d(x_channels, hidden_dim, kernel_size, padding=pad)
        self.input_condition = (
            nn.Conv1d(condition_channels, hidden_dim, kernel_size, padding=pad, bias=False) if condition_channels else None
        )
        self.step_embedding = nn.Sequential(
            SinusoidalEmbedding(hidden_dim), nn.Linear(hidden_dim, 4 * hidden_dim), nn.Mish(), nn.Linear(4 * hidden_dim, hidden_dim)
        )
        widths = [hidden_dim * m for m in dim_mults]
        self.down = nn.ModuleList()
        previous = hidden_dim
        for width in widths:
            self.down.append(nn.ModuleList([ResidualTemporalBlock(previous, width, hidden_dim, kernel_size),
                                            ResidualTemporalBlock(width, width, hidden_dim, kernel_size)]))
            previous = width
        self.middle = nn.ModuleList([ResidualTemporalBlock(previous, previous, hidden_dim, kernel_size),
                                     ResidualTemporalBlock(previous, previous, hidden_dim, kernel_size)])
        self.up = nn.ModuleList()
        for width, below in zip(reversed(widths), [*reversed(widths[:-1]), hidden_dim]):
            self.up.append(nn.ModuleList([ResidualTemporalBlock(previous + width, below, hidden_dim, kernel_size),
                                          ResidualTemporalBlock(below, below, hidden_dim, kernel_size)]))
            previous = below
        self.output = nn.Sequential(_ConvNormAct(hidden_dim, hidden_dim, kernel_size), nn.Conv1d(hidden_dim, out_channels, 1))

    def encode_condition(self, condition: torch.Tensor | None) -> torch.Tensor | None:
        """The condition's share of the input layer, ``[B, C_c, T] -> [B, H, T]`` (None without condition channels)."""
        if self.input_condition is None:
            return None
        if condition is None or condition.shape[1] != self.condition_channels:
            got = None if condition is None else condition.shape[1]
            raise ValueError(f"the condition must have {self.condition_channels} channels, got {got}")
        return self.input_condition(condition)

    def forward(self, x: torch.Tensor, t: torch.Tensor, condition_features: torch.Tensor | None = None) -> torch.Tensor:
        if x.ndim != 3 or x.shape[1] != self.x_channels:
            raise ValueError(f"x must be [B, {self.x_channels}, T], got shape {tuple(x.shape)}")
        h = self.input_x(x)
        if condition_features is not None:
            h = h + condition_features
        emb = self.step_embedding(t.reshape(-1).to(x.device))
        skips = []
        for first, second in self.down:
            h = second(first(h, emb), emb)
            skips.append(h)
        for block in self.middle:
            h = block(h, emb)
        for first, second in self.up:
            h = second(first(torch.cat([h, skips.pop()], 1), emb), emb)
        return self.output(h)
