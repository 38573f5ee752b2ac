"""The network of the diffusion planner (PDPP, Wang et al., CVPR 2023): a plan as a denoised sequence.

A plan of ``T`` steps is a ``[T, A + C + 2D]`` sequence: at each step the one-hot action (``A``
channels, the part that is diffused), the task class (``C`` channels, the same at every step), and two
observation blocks of ``D`` channels, the start observation at step 0 and the goal observation at step
``T − 1`` (zeros elsewhere). The task and the observations are the *condition*: they are held at their
given values at every denoising step (PDPP's projection of the conditioned entries), so only the action
channels are noised and denoised. PDPP writes start and goal into the same ``D`` channels (start at the
first step, goal at the last); here they have a block each, so a one-step plan (``T = 1``, the last step
of closed-loop replanning) still sees both.

- :meth:`PlanDiffusionModel.condition` builds the condition sequence; observations are standardised with
  the training statistics held as buffers (:meth:`set_observation_statistics`; identity until set).
- :meth:`PlanDiffusionModel.condition_features`: the U-Net's input-layer share of that sequence, computed from
  start, goal and task directly (the sequence is mostly zeros: a third of the dense convolution's arithmetic);
  training and sampling use it.
- :meth:`PlanDiffusionModel.denoise`: the :class:`~ddn_rl.modules.temporal_unet.TemporalUNet` estimate of
  the clean actions ``x̂_0`` from the noisy ones at diffusion step ``t`` (PDPP predicts ``x_0``, not the
  noise).
- :meth:`PlanDiffusionModel.predict_task`: the task classifier, an MLP on ``[o_start, o_goal]``
  (standardised); at test time its arg-max is the task condition, in training the true task is.
- :meth:`PlanDiffusionModel.sample`: ``K`` plans per query by DDIM from ``N(0, I)``
  (:class:`~ddn_rl.modules.noise_schedule.NoiseSchedule`), the condition's share of the U-Net's input
  layer computed once per query.

Examples:
    >>> import torch
    >>> model = PlanDiffusionModel(obs_dim=6, num_actions=4, num_tasks=2, hidden_dim=8, dim_mults=(1,), task_hidden=8)
    >>> start, goal = torch.randn(3, 6), torch.randn(3, 6)
    >>> cond = model.condition(start, goal, model.task_onehot(model.predict_task(start, goal).argmax(-1)), horizon=4)
    >>> cond.shape  # [B, C + 2D, T]
    torch.Size([3, 14, 4])
    >>> x0 = model.sample(start, goal, horizon=4, num_samples=5, jumps=3, generator=torch.Generator().manual_seed(0))
    >>> x0.shape  # [B, K, A, T]: the clean action channels of 5 sampled plans per query
    torch.Size([3, 5, 4, 4])
"""

from __future__ import annotations

from typing import Sequence

import torch
from torch import nn

from ddn_rl.modules.encoders import mlp
from ddn_rl.modules.noise_schedule import NoiseSchedule
from ddn_rl.modules.temporal_unet import TemporalUNet

__all__ = ["PlanDiffusionModel"]


class PlanDiffusionModel(nn.Module):
    """Temporal U-Net denoiser over ``[T, actions]`` conditioned on task and start/goal, plus the task MLP.

    Args:
        obs_dim: ``D``; num_actions: ``A``; num_tasks: ``C`` (0: no task condition, no classifier).
        hidden_dim, dim_mults, kernel_size: the U-Net (:class:`~ddn_rl.modules.temporal_unet.TemporalUNet`).
        diffusion_steps, schedule: the noise schedule (:class:`~ddn_rl.modules.noise_schedule.NoiseSchedule`).
        task_hidden, task_layers, activation: the task classifier MLP (``task_layers`` linear layers).
    """

    def __init__(
        self,
        obs_dim: int,
        num_actions: int,
        num_tasks: int,
        *,
        hidden_dim: int = 128,
        dim_mults: Sequence[int] = (1, 2, 4),
        kernel_size: int = 3,
        diffusion_steps: int = 200,
        schedule: str = "cosine",
        task_hidden: int = 256,
        task_layers: int = 2,
        activation: str = "relu",
    ):
        super().__init__()
        self.obs_dim, self.num_actions, self.num_tasks = int(obs_dim), int(num_actions), int(num_tasks)
        if self.obs_dim < 1 or self.num_actions < 1 or self.num_tasks < 0:
            raise ValueError(f"PlanDiffusionModel: obs_dim and num_actions must be >= 1 and num_tasks >= 0, "
                             f"got {obs_dim}, {num_actions}, {num_tasks}")
        self.unet = TemporalUNet(self.num_actions, self.num_tasks + 2 * self.obs_dim, self.num_actions,
                                 hidden_dim=hidden_dim, dim_mults=dim_mults, kernel_size=kernel_size)
        self.task_classifier = (
            mlp(2 * self.obs_dim, [task_hidden] * (task_layers - 1), self.num_tasks, activation) if self.num_tasks else None
        )
        self.schedule = NoiseSchedule(diffusion_steps, schedule)
        self.register_buffer("obs_mean", torch.zeros(self.obs_dim))
        self.register_buffer("obs_std", torch.ones(self.obs_dim))

    # -- inputs --------------------------------------------------------------------------------------
    @torch.no_grad()
    def set_observation_statistics(self, mean: torch.Tensor, std: torch.Tensor) -> None:
        """Standardise observations with these per-dimension statistics from now on (they travel in the state dict)."""
        if mean.shape != (self.obs_dim,) or std.shape != (self.obs_dim,):
            raise ValueError(f"observation statistics must be [{self.obs_dim}], got {tuple(mean.shape)} and {tuple(std.shape)}")
        if not (torch.isfinite(mean).all() and torch.isfinite(std).all() and (std > 0).all()):
            raise ValueError("observation statistics must be finite with a positive std")
        self.obs_mean.copy_(mean)
        self.obs_std.copy_(std)

    def standardize(self, obs: torch.Tensor) -> torch.Tensor:
        return (obs - self.obs_mean) / self.obs_std

    def predict_task(self, start: torch.Tensor, goal: torch.Tensor) -> torch.Tensor | None:
        """Task logits ``[B, C]`` from the start and goal observations (None without tasks)."""
        if self.task_classifier is None:
            return None
        return self.task_classifier(torch.cat([self.standardize(start), self.standardize(goal)], -1))

    def task_onehot(self, task: torch.Tensor | None) -> torch.Tensor | None:
        """``task [B]`` (int ids in ``[0, C)``) -> ``[B, C]`` one-hot (None without tasks)."""
        if self.num_tasks == 0 or task is None:
            return None
        task = task.long().reshape(-1)
        if task.numel() and (int(task.min()) < 0 or int(task.max()) >= self.num_tasks):
            raise ValueError(f"task ids must lie in [0, {self.num_tasks}), got [{int(task.min())}, {int(task.max())}] "
                             "(model.num_tasks is too small for these data)")
        return nn.functional.one_hot(task, self.num_tasks).float()

    def condition(self, start: torch.Tensor, goal: torch.Tensor, task: torch.Tensor | None, horizon: int) -> torch.Tensor:
        """The condition sequence ``[B, C + 2D, T]``: task at every step, start at step 0, goal at step ``T − 1``.

        ``task`` is ``[B, C]`` (one-hot or probabilities); it must be given when the model has tasks.
        """
        if horizon < 1:
            raise ValueError(f"horizon must be >= 1, got {horizon}")
        b = start.shape[0]
        parts = []
        if self.num_tasks:
            if task is None or task.shape != (b, self.num_tasks):
                raise ValueError(f"the task condition must be [{b}, {self.num_tasks}], got {None if task is None else tuple(task.shape)}")
            parts.append(task.to(start.dtype)[:, :, None].expand(b, self.num_tasks, horizon))
        obs = start.new_zeros(b, 2, self.obs_dim, horizon)
        obs[:, 0, :, 0] = self.standardize(start)
        obs[:, 1, :, -1] = self.standardize(goal)
        parts.append(obs.reshape(b, 2 * self.obs_dim, horizon))
        return torch.cat(parts, 1)

    def condition_features(self, start: torch.Tensor, goal: torch.Tensor, task: torch.Tensor | None, horizon: int) -> torch.Tensor:
        """The U-Net's condition features ``[B, H, T]``: ``unet.encode_condition(condition(...))`` without the sequence.

        The condition is sparse (the task at every step, the start only at step 0, the goal only at step
        ``T − 1``), so its convolution is three products with the kernel's taps, ``[B, C or D] @ [C or D, H·K]``,
        each tap then sent to the steps it reaches: about a third of the dense convolution's arithmetic, and
        none of the ``[B, C + 2D, T]`` zeros. The same features up to fp32 rounding (the sums in another order).
        """
        if horizon < 1:
            raise ValueError(f"horizon must be >= 1, got {horizon}")
        conv = self.unet.input_condition  # never None: the condition has 2D >= 2 channels
        b, d, c = start.shape[0], self.obs_dim, self.num_tasks
        if c and (task is None or task.shape != (b, c)):
            raise ValueError(f"the task condition must be [{b}, {c}], got {None if task is None else tuple(task.shape)}")
        hidden, _, k = conv.weight.shape
        taps = conv.weight.transpose(0, 1).reshape(c + 2 * d, hidden * k)  # [C + 2D, H·K]: channel-major
        pad = conv.padding[0]
        # reach[k, t] = 1 where tap k of the kernel centred on step t reads step t + k - pad
        source = torch.arange(horizon, device=start.device)[None, :] + torch.arange(k, device=start.device)[:, None] - pad
        dtype = taps.dtype
        features = (self.standardize(start) @ taps[c : c + d]).view(b, hidden, k) @ (source == 0).to(dtype)
        features = features + (self.standardize(goal) @ taps[c + d :]).view(b, hidden, k) @ (source == horizon - 1).to(dtype)
        if c:
            inside = ((source >= 0) & (source < horizon)).to(dtype)  # the task is at every step
            features = features + (task.to(dtype) @ taps[:c]).view(b, hidden, k) @ inside
        return features

    # -- denoising -----------------------------------------------------------------------------------
    def denoise(self, x_t: torch.Tensor, t: torch.Tensor, condition_features: torch.Tensor) -> torch.Tensor:
        """``x̂_0 [B, A, T]`` from the noisy actions ``x_t [B, A, T]`` at steps ``t [B]``."""
        return self.unet(x_t, t, condition_features)

    @torch.no_grad()
    def sample(
        self,
        start: torch.Tensor,
        goal: torch.Tensor,
        horizon: int,
        num_samples: int = 1,
        jumps: int = 10,
        eta: float = 0.0,
        generator: torch.Generator | None = None,
        task: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """The clean action channels ``[B, K, A, T]`` of ``K = num_samples`` plans per query, by DDIM.

        ``task [B, C]`` is the task condition (default: the one-hot arg-max of :meth:`predict_task`).
        The starting noise (and, for ``eta > 0``, each step's) is drawn from ``generator``.
        """
        b, k, device = start.shape[0], int(num_samples), start.device
        if self.num_tasks and task is None:
            task = self.task_onehot(self.predict_task(start, goal).argmax(-1))
        features = self.condition_features(start, goal, task, horizon)
        features = features.repeat_interleave(k, dim=0)  # [B*K, H, T]: each query's features for its K plans
        gen_device = generator.device if generator is not None else device

        def noise() -> torch.Tensor:
            return torch.randn(b * k, self.num_actions, horizon, generator=generator, device=gen_device).to(device)

        x = noise()
        times = self.schedule.jump_times(jumps).to(device)
        previous = torch.cat([times[1:], times.new_full((1,), -1)])
        x0 = x
        for t, t_prev in zip(times, previous):
            tt, tp = t.expand(b * k), t_prev.expand(b * k)
            x0 = self.denoise(x, tt, features)
            x = self.schedule.ddim_step(x, x0, tt, tp, eta, noise() if eta > 0 else None)
        return x0.reshape(b, k, self.num_actions, horizon)
