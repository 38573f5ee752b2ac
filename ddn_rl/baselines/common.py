"""Pieces the baselines share: config validation, feature standardisation, window helpers.

:func:`resolve_config` builds a system's ``model.*`` mapping into its structured config (a dataclass:
unknown keys and wrong types raise a :class:`~ddn_rl.utils.config.ConfigError` naming the key). :class:`FeatureStandardizer` holds per-dimension
mean and standard deviation of the training features as buffers (so they travel in checkpoints).
:func:`window_clips` cuts the walkthrough clips of a ``[B, T]`` window batch, :func:`planning_horizon`
reads the horizon a ``plan`` call asks for, and :func:`identity_ends` checks permutation outputs.

Examples:
    >>> import torch
    >>> from ddn_rl.baselines.upn import UPNConfig
    >>> resolve_config("upn", {"name": "upn", "hidden_dim": "8"}, UPNConfig)["hidden_dim"]
    8
    >>> resolve_config("upn", {"hiden_dim": 8}, UPNConfig)
    Traceback (most recent call last):
    ...
    ddn_rl.utils.config.ConfigError: model.hiden_dim: unknown key; known keys are ['activation', 'dynamics_layers', ...]
    >>> s = FeatureStandardizer(3)
    >>> s.update(torch.tensor([[0.0, 1.0, 2.0], [2.0, 1.0, 4.0]]))
    >>> s.finalize()
    >>> s(torch.tensor([[1.0, 1.0, 3.0]]))
    tensor([[0., 0., 0.]])
"""

from __future__ import annotations

from typing import Any, Mapping

import torch
from torch import nn

from ddn_rl.data.queries import start_entry
from ddn_rl.utils.config import build_config, config_dict
from ddn_rl.utils.finite import all_finite

__all__ = [
    "FeatureStandardizer",
    "check_permutations",
    "frames_of_start",
    "planning_horizon",
    "resolve_config",
    "window_clips",
]


def resolve_config(system_name: str, config: Mapping[str, Any] | None, schema: type) -> dict:
    """``config`` (a mapping or ``DictConfig``) built into the dataclass ``schema``, as a plain dict.

    A ``name`` key equal to ``system_name`` is accepted and dropped (hydra model configs carry it).
    OmegaConf checks keys and types (:func:`~ddn_rl.utils.config.build_config`): an int field takes
    ints (and their strings), a float field ints too, a bool field true/false (and yes/no).
    """
    config = dict(config or {})
    name = config.pop("name", system_name)
    if name != system_name:
        raise ValueError(f"model.name: {name!r} does not match the system being built ({system_name!r})")
    return config_dict(build_config(schema, config, "model"))


def require_positive(cfg: Mapping[str, Any], *keys: str) -> None:
    """Raise a ValueError naming ``model.<key>`` for every listed key that is not > 0."""
    for key in keys:
        if not cfg[key] > 0:
            raise ValueError(f"model.{key}: must be > 0, got {cfg[key]!r}")


def require_choice(cfg: Mapping[str, Any], key: str, choices) -> None:
    if cfg[key] not in choices:
        raise ValueError(f"model.{key}: {cfg[key]!r} is not one of {sorted(choices)}")


def planning_horizon(system, td) -> int:
    """The horizon a ``plan`` call asks for: ``td["horizon"]`` (one value for the batch) or the system's."""
    if "horizon" not in td.keys():
        return int(system.horizon)
    h = torch.as_tensor(td.get("horizon")).reshape(-1)
    if h.numel() == 0 or not bool((h == h[0]).all()):
        raise ValueError(f"td['horizon'] must hold one horizon for the whole batch, got {h.tolist()}")
    value = int(h[0])
    if value < 1:
        raise ValueError(f"td['horizon'] must be >= 1, got {value}")
    return value


def window_clips(batch) -> torch.Tensor:
    """The ``T + 1`` walkthrough clips of a ``[B, T]`` window batch: ``[B, T+1, D]`` (docs/architecture.md)."""
    return torch.cat([batch["observation"][:, :1], batch["next", "observation"]], dim=1)


def frames_of_start(td, frames_key: str = "observation_frames") -> torch.Tensor:
    """The frames of the start observation, ``[B, F, D_frame]``.

    ``td`` is a planning query (batch ``[B]``: ``observation_frames [B, F, D]``) or a window batch
    (``[B, T]``: ``observation_frames [B, T, F, D]``, the start is step 0, or ``start_observation_frames``,
    the start's frames alone: ``batch_frames="start"``). Without frames the start observation is one
    frame: ``observation[:, None]``.
    """
    batch_dims = len(td.batch_size)
    keys = td.keys()
    if batch_dims == 2 and isinstance(frames_key, str) and start_entry(frames_key) in keys:
        frames_key = start_entry(frames_key)
    if frames_key in keys:
        frames = td.get(frames_key)
        if batch_dims == 2:
            frames = frames[:, 0]
        if frames.ndim != 3:
            raise ValueError(f"{frames_key} must be [B, F, D] per start observation, got shape {tuple(frames.shape)}")
        return frames
    obs = td.get("observation")
    if batch_dims == 2:
        obs = obs[:, 0]
    return obs[:, None]


def check_permutations(perm: torch.Tensor, n: int) -> torch.Tensor:
    """Assert ``perm [B, n]`` are permutations with ``perm[:, 0] == 0`` and ``perm[:, -1] == n - 1``."""
    if perm.ndim != 2 or perm.shape[1] != n:
        raise RuntimeError(f"ordering has shape {tuple(perm.shape)}, expected [B, {n}]")
    ok = (perm.sort(dim=1).values == torch.arange(n, device=perm.device)).all()
    if not ok or not bool((perm[:, 0] == 0).all()) or not bool((perm[:, -1] == n - 1).all()):
        raise RuntimeError("ordering is not a permutation with fixed first and last clip")
    return perm


def check_clips(system, clips: torch.Tensor) -> None:
    """Clear errors for bad walkthrough inputs ``[B, N, D]``."""
    if clips.ndim != 3:
        raise ValueError(f"clips must be [B, N, D], got shape {tuple(clips.shape)}")
    if clips.shape[1] < 2:
        raise ValueError(f"a walkthrough needs at least 2 clips (first and last), got {clips.shape[1]}")
    if clips.shape[-1] != system.obs_dim:
        raise ValueError(f"clips have width {clips.shape[-1]}, but this {system.system_name} model was built for width {system.obs_dim}")
    if not all_finite(clips):
        raise ValueError("clips contain NaN or inf values")


class FeatureStandardizer(nn.Module):
    """Per-dimension ``(x - mean) / std`` with statistics accumulated from training features.

    Call :meth:`update` on batches ``[..., D]``, then :meth:`finalize`. Until then (and for a dimension
    whose std is below ``eps``) it divides by 1. Statistics are float64 sums while accumulating and
    float32 buffers afterwards.
    """

    def __init__(self, dim: int, eps: float = 1e-6):
        super().__init__()
        self.dim = int(dim)
        self.eps = float(eps)
        self.register_buffer("mean", torch.zeros(self.dim))
        self.register_buffer("std", torch.ones(self.dim))
        self._sum = None
        self._sumsq = None
        self._count = 0

    def reset(self) -> None:
        self._sum = torch.zeros(self.dim, dtype=torch.float64)
        self._sumsq = torch.zeros(self.dim, dtype=torch.float64)
        self._count = 0

    @torch.no_grad()
    def update(self, x: torch.Tensor) -> None:
        if x.shape[-1] != self.dim:
            raise ValueError(f"feature width {x.shape[-1]} does not match the standardiser's {self.dim}")
        if self._sum is None:
            self.reset()
        flat = x.reshape(-1, self.dim).to(torch.float64).cpu()
        if x.dtype == torch.float64 and x.device.type == "cpu":  # flat may be x itself: not ours to square in place
            flat = flat.clone()
        self._sum += flat.sum(0)
        self._sumsq += flat.square_().sum(0)  # in place: the same values as pow(2), without another copy
        self._count += flat.shape[0]

    @torch.no_grad()
    def finalize(self) -> None:
        if not self._count:
            raise ValueError("FeatureStandardizer.finalize: no features were seen (empty training set?)")
        mean = self._sum / self._count
        var = (self._sumsq / self._count - mean.pow(2)).clamp_min(0.0)
        std = var.sqrt()
        std = torch.where(std < self.eps, torch.ones_like(std), std)
        self.mean.copy_(mean.to(self.mean))
        self.std.copy_(std.to(self.std))
        self._sum = self._sumsq = None
        self._count = 0

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self.mean) / self.std
